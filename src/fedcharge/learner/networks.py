"""Networks of the SAC learner (docs/model.md §5), as pure JAX functions of plain parameter pytrees.

* The **actor**: obs (B, D) -> 4 x 128 ReLU -> two heads, mu (B, 1) and log sigma (B, 1);
  a reparameterised Gaussian sample u = mu + sigma * eps is squashed, y = tanh(u) in (-1, 1),
  and mapped affinely onto the action a = scale * y + bias in [action_low, action_high].
  The log-probability SAC uses is that of the *normalised* action y (Gaussian log-density minus
  the tanh correction log(1 - tanh(u)^2)), as in Stable-Baselines3 and Haarnoja et al.: the
  target entropy -dim(A) is calibrated for actions in [-1, 1]. The density of the action a the
  environment receives is ``log_prob - dim(A) * log(scale)``; the constant only shifts SAC's
  entropy scale. With the paper's a in [-0.2, 0.2] the a-space maximum entropy is log(0.4) = -0.92,
  just above -dim(A) = -1: measured in a-space, the default target would demand a nearly uniform
  policy and alpha ran away (1 -> ~10 in 60 short rounds).
* The **twin critic**: K (= 2) independent critics (s || a) (B, D + 1) -> 128 -> 128 -> 128 -> 1,
  ReLU, a list of K networks evaluated one after the other inside the compiled update (measured
  8-12 % faster per update than one batched product over stacked weights on a 2-core machine).

Parameters are dicts of ``jax.Array`` (pytrees); a dense layer is ``{"w": (in, out), "b": (out,)}``
and computes ``x @ w + b``. Initialisation is PyTorch's ``nn.Linear`` default (weights and biases
uniform in +-1/sqrt(in)). Arrays built from numpy are copies (``jnp.array``), never views of the
caller's memory: the compiled update donates (reuses) its state's buffers. What federation
exchanges is laid out as PyTorch modules would name and shape it (``actor.trunk.0.weight``
(out, in), ``critic1.net.0.weight`` ...): :func:`actor_to_flat` / :func:`critic_member_to_flat`
and their inverses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

_LOG2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)

Params = dict[str, Any]  #: a pytree of jax arrays
Critics = list[list[Params]]  #: K critics, each a list of dense layers


class ActorSpec(NamedTuple):
    """The actor's constants (hashable: a static argument of the compiled functions)."""

    action_scale: float  #: (a_max - a_min) / 2, fraction of capacity per hour
    action_bias: float  #: (a_max + a_min) / 2
    log_std_min: float
    log_std_max: float

    @classmethod
    def of(cls, action_low: float, action_high: float, log_std_bounds: Sequence[float]) -> "ActorSpec":
        """The spec of an actor on [action_low, action_high] (low < high)."""
        if not action_high > action_low:
            raise ValueError(f"action_high ({action_high}) must exceed action_low ({action_low})")
        return cls((float(action_high) - float(action_low)) / 2.0, (float(action_high) + float(action_low)) / 2.0,
                   float(log_std_bounds[0]), float(log_std_bounds[1]))


# ---------------------------------------------------------------------------- initialisation
# On the host with numpy (no compiled program to build), then copied onto the device once.
def init_dense(rng: np.random.Generator, fan_in: int, fan_out: int) -> dict[str, np.ndarray]:
    """One dense layer, ``{"w": (fan_in, fan_out), "b": (fan_out,)}``, PyTorch's default init
    (uniform in +-1/sqrt(fan_in)), float32."""
    bound = 1.0 / math.sqrt(fan_in)
    return {"w": rng.uniform(-bound, bound, (fan_in, fan_out)).astype(np.float32),
            "b": rng.uniform(-bound, bound, (fan_out,)).astype(np.float32)}


def init_actor(rng: np.random.Generator, obs_dim: int, hidden: Sequence[int], action_dim: int = 1) -> Params:
    """``{"trunk": [dense, ...], "mu": dense, "log_std": dense}``."""
    trunk, d = [], obs_dim
    for h in hidden:
        trunk.append(init_dense(rng, d, h))
        d = h
    return {"trunk": trunk, "mu": init_dense(rng, d, action_dim), "log_std": init_dense(rng, d, action_dim)}


def init_twin_critic(rng: np.random.Generator, in_dim: int, hidden: Sequence[int], num_critics: int = 2
                     ) -> Critics:
    """K independently initialised critics (one after the other), each a list of dense layers
    ``in_dim -> hidden... -> 1``."""
    dims = [in_dim, *hidden, 1]
    return [[init_dense(rng, i, o) for i, o in zip(dims[:-1], dims[1:])] for _ in range(num_critics)]


# ---------------------------------------------------------------------------- the actor
def actor_dist(params: Params, obs: jax.Array, spec: ActorSpec) -> tuple[jax.Array, jax.Array]:
    """obs (B, D) -> (mu (B, A), log_std (B, A) clamped to the spec's bounds)."""
    h = obs
    for layer in params["trunk"]:
        h = jax.nn.relu(h @ layer["w"] + layer["b"])
    mu = h @ params["mu"]["w"] + params["mu"]["b"]
    log_std = jnp.clip(h @ params["log_std"]["w"] + params["log_std"]["b"], spec.log_std_min, spec.log_std_max)
    return mu, log_std


def squashed_gaussian_log_prob(u: jax.Array, mu: jax.Array, log_std: jax.Array, action_scale: float) -> jax.Array:
    """log pi(a) of a = scale * tanh(u) + bias with u ~ N(mu, exp(log_std)^2), summed over the action dim.

    ``action_scale=1`` gives the density of the normalised action tanh(u) in (-1, 1).
    ``u``, ``mu``, ``log_std``: (B, A). Returns (B, 1). Uses the exact, stable identity
    ``log(1 - tanh(u)^2) = 2 * (log 2 - u - softplus(-2u))`` (no epsilon).
    """
    eps = (u - mu) * jnp.exp(-log_std)
    log_normal = -0.5 * jnp.square(eps) - log_std - _HALF_LOG_2PI
    log_det = 2.0 * (_LOG2 - u - jax.nn.softplus(-2.0 * u)) + math.log(action_scale)
    return jnp.sum(log_normal - log_det, axis=-1, keepdims=True)


def actor_sample(params: Params, obs: jax.Array, noise: jax.Array, spec: ActorSpec) -> tuple[jax.Array, jax.Array]:
    """Reparameterised sample: obs (B, D), noise eps ~ N(0, 1) (B, A) -> action (B, A) in [low, high]
    and log_prob (B, 1), the log-density of the normalised action tanh(u) (what SAC's losses use)."""
    mu, log_std = actor_dist(params, obs, spec)
    u = mu + jnp.exp(log_std) * noise
    return jnp.tanh(u) * spec.action_scale + spec.action_bias, squashed_gaussian_log_prob(u, mu, log_std, 1.0)


def actor_mean_action(params: Params, obs: jax.Array, spec: ActorSpec) -> jax.Array:
    """Deterministic action: the squashed mean ``scale * tanh(mu) + bias``. (B, D) -> (B, A)."""
    mu, _ = actor_dist(params, obs, spec)
    return jnp.tanh(mu) * spec.action_scale + spec.action_bias


# ---------------------------------------------------------------------------- the twin critic
def critic_net(layers: list[Params], x: jax.Array) -> jax.Array:
    """One critic: x (B, in) -> (B, 1), ReLU between the dense layers."""
    h = x @ layers[0]["w"] + layers[0]["b"]
    for layer in layers[1:]:
        h = jax.nn.relu(h) @ layer["w"] + layer["b"]
    return h


def twin_critic(params: Critics, x: jax.Array) -> jax.Array:
    """x (B, in) -> the value of every member, (K, B, 1)."""
    return jnp.stack([critic_net(member, x) for member in params])


# ---------------------------------------------------------------------------- exchange layout
def actor_to_flat(params: Params) -> dict[str, np.ndarray]:
    """The actor as ``{"trunk.0.weight": (out, in), "trunk.0.bias": (out,), ..., "mu.weight", "mu.bias",
    "log_std.weight", "log_std.bias"}`` float32 numpy copies (PyTorch's ``nn.Linear`` layout)."""
    out: dict[str, np.ndarray] = {}
    for i, layer in enumerate(params["trunk"]):
        out[f"trunk.{2 * i}.weight"] = np.array(layer["w"], dtype=np.float32).T.copy()
        out[f"trunk.{2 * i}.bias"] = np.array(layer["b"], dtype=np.float32)
    for head in ("mu", "log_std"):
        out[f"{head}.weight"] = np.array(params[head]["w"], dtype=np.float32).T.copy()
        out[f"{head}.bias"] = np.array(params[head]["b"], dtype=np.float32)
    return out


def actor_from_flat(flat: dict[str, np.ndarray], like: Params) -> Params:
    """Inverse of :func:`actor_to_flat` (``like``: an actor of the same shapes)."""
    dense = lambda name: {"w": jnp.array(flat[f"{name}.weight"].T), "b": jnp.array(flat[f"{name}.bias"])}  # noqa: E731
    return {"trunk": [dense(f"trunk.{2 * i}") for i in range(len(like["trunk"]))],
            "mu": dense("mu"), "log_std": dense("log_std")}


def critic_member_to_flat(params: Critics, k: int) -> dict[str, np.ndarray]:
    """Member ``k`` as one critic network ``{"net.0.weight": (out, in), "net.0.bias": (out,), ...}``."""
    out: dict[str, np.ndarray] = {}
    for li, layer in enumerate(params[k]):
        out[f"net.{2 * li}.weight"] = np.array(layer["w"], dtype=np.float32).T.copy()
        out[f"net.{2 * li}.bias"] = np.array(layer["b"], dtype=np.float32)
    return out


def critic_from_flat(members: Sequence[dict[str, np.ndarray]], like: Critics) -> Critics:
    """The twin critic from one :func:`critic_member_to_flat` dict per member."""
    return [[{"w": jnp.array(m[f"net.{2 * li}.weight"].T), "b": jnp.array(m[f"net.{2 * li}.bias"])}
             for li in range(len(like[0]))] for m in members]


def flat_shapes(params: Params | Critics, prefix: str) -> dict[str, tuple[int, ...]]:
    """Keys and shapes of :func:`actor_to_flat` (``prefix="actor."``) or of one critic member
    (:func:`critic_member_to_flat`, ``prefix="critic1."``), without copying anything."""
    if isinstance(params, dict):
        shapes = {}
        for i, layer in enumerate(params["trunk"]):
            shapes[f"{prefix}trunk.{2 * i}.weight"] = tuple(layer["w"].shape[::-1])
            shapes[f"{prefix}trunk.{2 * i}.bias"] = tuple(layer["b"].shape)
        for head in ("mu", "log_std"):
            shapes[f"{prefix}{head}.weight"] = tuple(params[head]["w"].shape[::-1])
            shapes[f"{prefix}{head}.bias"] = tuple(params[head]["b"].shape)
        return shapes
    return {key: s for li, layer in enumerate(params[0])
            for key, s in ((f"{prefix}net.{2 * li}.weight", tuple(layer["w"].shape[::-1])),
                           (f"{prefix}net.{2 * li}.bias", tuple(layer["b"].shape)))}
