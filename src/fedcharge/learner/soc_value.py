"""The hybrid controller's learned correction of the planner's value of SoC (``hybrid.enabled``).

A small ReLU network w(x) of the post-decision state's features x (:data:`fedcharge.planning.hybrid.FEATURES`):
the reward per unit of SoC after the step that the MPC's plan misses (:mod:`fedcharge.planning.hybrid`). It is
fitted, with a Huber loss and AdamW, to the samples of the correction the agent draws on its own training sessions
each round (:meth:`HybridPlanner.soc_value_samples`), kept in a buffer like SAC's transitions. It is part of the
agent's federated weights (``soc_value.*``), averaged with the actor and critics each round.
"""

from __future__ import annotations

import functools
import weakref
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from fedcharge.config import HybridConfig
from fedcharge.learner.networks import init_dense
from fedcharge.planning.forecast import ModelForecaster
from fedcharge.planning.hybrid import FEATURES, HybridPlanner

PREFIX = "soc_value."


def _forward(layers: list[dict[str, jax.Array]], x: jax.Array) -> jax.Array:
    for layer in layers[:-1]:
        x = jax.nn.relu(x @ layer["w"] + layer["b"])
    return (x @ layers[-1]["w"] + layers[-1]["b"])[:, 0]


@functools.partial(jax.jit, static_argnums=(5,))
def _fit(layers: list[dict[str, jax.Array]], opt_state: Any, X: jax.Array, y: jax.Array, batches: jax.Array,
         opt: optax.GradientTransformation, delta: jax.Array) -> tuple[Any, Any, jax.Array]:
    """``batches`` (n, B) row indices: n AdamW steps on the Huber loss; returns the new state and the mean loss."""

    def step(carry: tuple[Any, Any], idx: jax.Array) -> tuple[tuple[Any, Any], jax.Array]:
        params, state = carry
        loss, grads = jax.value_and_grad(
            lambda p: optax.huber_loss(_forward(p, X[idx]), y[idx], delta=delta).mean())(params)
        updates, state = opt.update(grads, state, params)
        return (optax.apply_updates(params, updates), state), loss

    (layers, opt_state), losses = jax.lax.scan(step, (layers, opt_state), batches)
    return layers, opt_state, losses.mean()


@functools.lru_cache(maxsize=8)
def _optimizer(learning_rate: float, weight_decay: float) -> optax.GradientTransformation:
    """AdamW; one object per setting, so agents with the same settings share one compiled :func:`_fit`."""
    return optax.adamw(learning_rate, weight_decay=weight_decay)


class SoCValue:
    """The correction network, its AdamW state and its sample buffer.

    Args:
        cfg: the run's ``hybrid`` settings (hidden widths, learning rate, buffer, batch, Huber delta).
        seed: initialisation and batch seed.
    """

    def __init__(self, cfg: HybridConfig, seed: int = 0) -> None:
        self.cfg = cfg
        self.seed = int(seed)
        dims = [len(FEATURES), *cfg.hidden, 1]
        rng = np.random.default_rng([self.seed, 7])
        self.layers = [{k: jnp.array(v) for k, v in init_dense(rng, i, o).items()} for i, o in zip(dims[:-1], dims[1:])]
        self.opt = _optimizer(float(cfg.learning_rate), float(cfg.weight_decay))
        self.opt_state = self.opt.init(self.layers)
        self._delta = jnp.float32(cfg.huber_delta)
        self._np = self._numpy_layers()
        cap = int(cfg.buffer_size)
        self.X = np.zeros((cap, len(FEATURES)), dtype=np.float32)
        self.y = np.zeros(cap, dtype=np.float32)
        self.size = self.pos = 0
        self.rng = np.random.default_rng([self.seed, 8])

    def _numpy_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        return [(np.asarray(layer["w"], dtype=np.float64), np.asarray(layer["b"], dtype=np.float64))
                for layer in self.layers]

    # ------------------------------------------------------------------ the correction
    def __call__(self, X: np.ndarray) -> np.ndarray:
        """w (B,), reward per unit of SoC, for features X (B, len(FEATURES)); numpy, for one row at a time as
        fast as for many."""
        h = np.asarray(X, dtype=np.float64)
        for w, b in self._np[:-1]:
            h = np.maximum(h @ w + b, 0.0)
        w, b = self._np[-1]
        out: np.ndarray = (h @ w + b)[:, 0]
        return out

    # ------------------------------------------------------------------ learning
    def add(self, X: np.ndarray, y: np.ndarray) -> None:
        """Store samples (features (n, F), targets (n,)); the oldest are overwritten once the buffer is full."""
        cap = self.X.shape[0]
        X, y = np.asarray(X, np.float32)[-cap:], np.asarray(y, np.float32)[-cap:]
        idx = (self.pos + np.arange(len(y))) % cap
        self.X[idx], self.y[idx] = X, y
        self.pos = int((self.pos + len(y)) % cap)
        self.size = min(self.size + len(y), cap)

    def fit(self, num_updates: int) -> float | None:
        """``num_updates`` AdamW steps on batches from the buffer; the mean loss, or None (nothing done) while the
        buffer holds fewer than a batch."""
        B = int(self.cfg.batch_size)
        if num_updates <= 0 or self.size < B:
            return None
        batches = jnp.asarray(self.rng.integers(0, self.size, (int(num_updates), B)), dtype=jnp.int32)
        self.layers, self.opt_state, loss = _fit(self.layers, self.opt_state, jnp.asarray(self.X[: self.size]),
                                                 jnp.asarray(self.y[: self.size]), batches, self.opt, self._delta)
        self._np = self._numpy_layers()
        return float(loss)

    # ------------------------------------------------------------------ federation weights
    def weight_shapes(self) -> dict[str, tuple[int, ...]]:
        """Keys and shapes of :meth:`get_weights`."""
        return {k: v.shape for k, v in self.get_weights().items()}

    def get_weights(self) -> dict[str, np.ndarray]:
        """``soc_value.net.<2i>.weight`` (out, in) and ``.bias`` (out,) of each layer i, float32 copies."""
        out = {}
        for i, layer in enumerate(self.layers):
            out[f"{PREFIX}net.{2 * i}.weight"] = np.array(layer["w"], dtype=np.float32).T.copy()
            out[f"{PREFIX}net.{2 * i}.bias"] = np.array(layer["b"], dtype=np.float32)
        return out

    def set_weights(self, weights: dict[str, np.ndarray]) -> None:
        """Load the network from a :meth:`get_weights`-shaped dict (shapes checked by the caller)."""
        self.layers = [{"w": jnp.array(np.asarray(weights[f"{PREFIX}net.{2 * i}.weight"], np.float32).T),
                        "b": jnp.array(np.asarray(weights[f"{PREFIX}net.{2 * i}.bias"], np.float32))}
                       for i in range(len(self.layers))]
        self._np = self._numpy_layers()

    # ------------------------------------------------------------------ full state
    def state_dict(self) -> dict[str, Any]:
        """Everything to resume identically: the network and AdamW leaves, the buffer, the batch RNG's state."""
        return {"leaves": [np.array(a) for a in jax.tree.leaves((self.layers, self.opt_state))],
                "X": self.X[: self.size].copy(), "y": self.y[: self.size].copy(), "pos": self.pos,
                "rng": self.rng.bit_generator.state}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict`."""
        leaves, treedef = jax.tree.flatten((self.layers, self.opt_state))
        saved = list(d["leaves"])
        if len(saved) != len(leaves) or any(np.shape(a) != np.shape(b) for a, b in zip(saved, leaves)):
            raise ValueError("the hybrid's SoC-value state does not fit this network (hybrid.hidden differs?)")
        self.layers, self.opt_state = jax.tree.unflatten(treedef, [jnp.array(a, dtype=b.dtype)
                                                                   for a, b in zip(saved, leaves)])
        self._np = self._numpy_layers()
        X, y = np.asarray(d["X"], np.float32), np.asarray(d["y"], np.float32)
        cap = self.X.shape[0]
        self.size = min(len(y), cap)
        self.X[: self.size], self.y[: self.size] = X[: self.size], y[: self.size]
        self.pos = int(d["pos"]) % cap
        self.rng.bit_generator.state = d["rng"]


# ---------------------------------------------------------------------- a round's learning
_PLANNERS: weakref.WeakKeyDictionary[Any, HybridPlanner] = weakref.WeakKeyDictionary()


def planner_for_env(env: Any, value: SoCValue | None) -> HybridPlanner:
    """The hybrid planner of an :class:`~fedcharge.env.EVChargingEnv`'s EV (its battery and reward, the MPC's
    forecast from the training-hours price model, the env's price scaling), with ``value`` as its correction;
    built once per env."""
    env = getattr(env, "unwrapped", env)
    planner = _PLANNERS.get(env)
    if planner is None:
        model = env.price_model if env.price_model is not None else env.sampler.prices.training_model()
        forecaster = ModelForecaster(model, persistence_weight=env.config.evaluation.mpc_persistence_weight)
        planner = HybridPlanner(env.config, forecaster, env.price_mean_usd_per_mwh, env.price_std_usd_per_mwh)
        _PLANNERS[env] = planner
    planner.soc_value = value
    return planner


def train_soc_value_round(value: SoCValue, env: Any, rng: np.random.Generator) -> dict[str, float]:
    """One round of the hybrid's learning on an EV's own training sessions: ``hybrid.sessions_per_round``
    sessions drawn from ``env``'s sampler, each replayed by the hybrid with the current correction for its
    samples (:meth:`HybridPlanner.soc_value_samples`), stored; then ``hybrid.updates_per_round`` steps.
    Returns ``soc_value_loss`` (0.0 before the first fit) and ``soc_value_samples`` (this round's)."""
    planner = planner_for_env(env, value)
    sampler = getattr(env, "unwrapped", env).sampler
    n = 0
    for _ in range(int(value.cfg.sessions_per_round)):
        X, y = planner.soc_value_samples(sampler.sample(rng), float(value.cfg.soc_step))
        value.add(X, y)
        n += len(y)
    loss = value.fit(int(value.cfg.updates_per_round))
    return {"soc_value_loss": 0.0 if loss is None else loss, "soc_value_samples": float(n)}
