"""Soft Actor-Critic agent of one EV user (docs/model.md §5), the local learner of paper Algorithm 1.

:class:`SACAgent` holds one user's learner: the networks, their targets, the temperature, the three
Adam states and the PRNG keys (a :class:`~fedcharge.learner.update.TrainState`), and the replay
buffer. Its gradient steps are :func:`fedcharge.learner.update.update_many`: the whole update
(critic target, critic loss and step, actor loss and step, temperature, Polyak; the update module
reads in that order), many steps a call, compiled once by XLA.

log pi is the log-density of the normalised action tanh(u) in (-1, 1) (Stable-Baselines3's
convention; see :mod:`fedcharge.learner.networks`), so the entropy and ``target_entropy``
(default -dim(A)) are on that scale whatever [a_min, a_max] is.

Randomness: the agent's seed gives three independent PRNG keys (initialisation, update, acting):
the update key draws every batch's indices and policy noise inside the compiled loop, the acting
key the behaviour policy's noise. A seeded agent fed the same transitions is bit-for-bit
reproducible on the same machine, and :meth:`save` / :meth:`load` carry the whole state (keys and
buffer included), so a reloaded agent continues exactly as the original would.

State files (:meth:`save`): a NumPy ``.npz`` (a zip of arrays; read without pickle) holding a JSON
header (format, constructor arguments, update count, the state's leaves: dtype and shape of each),
the state's leaves packed into one flat array per dtype, the acting key and the buffer's filled rows:
a handful of members whatever the networks' depth, so a round's save and restore cost about what
their bytes do.
"""

from __future__ import annotations

import functools
import json
import math
import os
import zipfile
from collections.abc import Sequence
from typing import Any, BinaryIO

import jax
import jax.numpy as jnp
import numpy as np

from fedcharge.config import HybridConfig, SACConfig
from fedcharge.learner.buffer import ReplayBuffer
from fedcharge.learner.networks import (
    ActorSpec,
    Params,
    actor_from_flat,
    actor_to_flat,
    critic_from_flat,
    critic_member_to_flat,
    flat_shapes,
    init_actor,
    init_twin_critic,
)
from fedcharge.learner.post_decision import PostDecisionModel, Prepared
from fedcharge.learner.runtime import check_device
from fedcharge.learner.soc_value import SoCValue
from fedcharge.learner.update import (
    Hyper,
    TrainState,
    UpdateSpec,
    act_mean,
    act_mean_rows,
    act_sample,
    init_opt_states,
    obs_in,
    q_values,
    update_many,
)

ACTION_DIM = 1
STATE_FORMAT = "fedcharge-sac-jax/2"  #: the header's ``format`` of a state file this learner writes
_NUM_CRITICS = 2

__all__ = ["ACTION_DIM", "ConfigMismatchError", "LegacyStateError", "SACAgent", "check_device",
           "check_same_config"]


def agent_seeds(seed: int) -> tuple[int, int, int]:
    """The agent's three independent 32-bit seeds from its one integer seed: initialisation, update, acting."""
    init_seed, update_seed, act_seed = np.random.SeedSequence(int(seed)).generate_state(3, dtype=np.uint32)
    return int(init_seed), int(update_seed), int(act_seed)


def update_spec(obs_dim: int, cfg: SACConfig, post_decision: PostDecisionModel | None) -> UpdateSpec:
    """What shapes the compiled update for these networks and settings."""
    return UpdateSpec(obs_dim=int(obs_dim), batch_size=int(cfg.batch_size), obs_transform=str(cfg.obs_transform),
                      critic_loss=str(cfg.critic_loss),
                      soc_index=post_decision.soc_index if post_decision is not None else None)


def hyper(action_low: float, action_high: float, cfg: SACConfig, post_decision: PostDecisionModel | None) -> Hyper:
    """The update's numbers for this agent."""
    return Hyper(
        actor=ActorSpec.of(action_low, action_high, cfg.log_std_bounds), gamma=float(cfg.gamma), tau=float(cfg.tau),
        target_entropy=float(cfg.target_entropy) if cfg.target_entropy is not None else -float(ACTION_DIM),
        lr_actor=float(cfg.lr_actor), lr_critic=float(cfg.lr_critic), lr_alpha=float(cfg.lr_alpha),
        reward_scale=float(cfg.reward_scale), obs_clip=float(cfg.obs_clip), huber_delta=float(cfg.huber_delta),
        post_decision=post_decision)


def _raw_key(seed: int) -> np.ndarray:
    """``jax.random.PRNGKey(seed)`` of a 32-bit seed, (2,) uint32, made without a JAX computation."""
    return np.array([0, seed], dtype=np.uint32)


def initial_state(seed: int, obs_dim: int, cfg: SACConfig, post_decision: bool, device: Any) -> TrainState:
    """A fresh :class:`TrainState` from the agent's seed: networks drawn on the host (numpy, PyTorch's
    default init), targets equal to the critics, log_alpha = log(initial_alpha), zero Adam states."""
    init_seed, update_seed, _ = agent_seeds(seed)
    rng = np.random.default_rng(init_seed)
    actor = init_actor(rng, obs_dim, cfg.actor_hidden, ACTION_DIM)
    # post_decision: the networks are W_k(post-decision state), no action input
    critic = init_twin_critic(rng, obs_dim + (0 if post_decision else ACTION_DIM), cfg.critic_hidden, _NUM_CRITICS)
    with jax.default_device(device):
        actor_j, critic_j, target_j = (jax.tree.map(jnp.array, t) for t in (actor, critic, critic))
        log_alpha = jnp.array(np.log(cfg.initial_alpha), dtype=jnp.float32)
        actor_opt, critic_opt, alpha_opt = init_opt_states(actor_j, critic_j, log_alpha)
        return TrainState(actor_j, critic_j, target_j, log_alpha, actor_opt, critic_opt, alpha_opt,
                          jnp.array(_raw_key(update_seed)))


@functools.lru_cache(maxsize=16)
def _template(obs_dim: int, actor_hidden: tuple[int, ...], critic_hidden: tuple[int, ...], post_decision: bool
              ) -> TrainState:
    """A :class:`TrainState` of these networks (its structure, shapes and dtypes: what a loaded state must
    have), made once per process and layout; never trained (its arrays are shared)."""
    cfg = SACConfig(actor_hidden=list(actor_hidden), critic_hidden=list(critic_hidden))
    return initial_state(0, obs_dim, cfg, post_decision, jax.devices("cpu")[0])


#: a state's leaves as a state file lists them: (dtype name, shape) of each, in the TrainState's order
LeafLayout = tuple[tuple[str, tuple[int, ...]], ...]


def pack_leaves(leaves: list[np.ndarray]) -> tuple[dict[str, np.ndarray], LeafLayout]:
    """The leaves concatenated into one flat array per dtype (in order of first appearance), and their layout."""
    arrays = [np.asarray(a) for a in leaves]
    layout = tuple((a.dtype.name, a.shape) for a in arrays)
    flats = {dt: np.concatenate([a.reshape(-1) for a, (d, _) in zip(arrays, layout) if d == dt])
             for dt in dict.fromkeys(d for d, _ in layout)}
    return flats, layout


def unpack_leaves(flats: dict[str, np.ndarray], layout: LeafLayout) -> list[np.ndarray]:
    """:func:`pack_leaves` inverted: views of ``flats`` (numpy), one per leaf of ``layout``."""
    pos = dict.fromkeys(flats, 0)
    out = []
    for dt, shape in layout:
        n = math.prod(shape)
        out.append(flats[dt][pos[dt]:pos[dt] + n].reshape(shape))
        pos[dt] += n
    return out


@functools.partial(jax.jit, static_argnums=1)
def _unpack_on_device(flats: dict[str, jax.Array], layout: LeafLayout) -> list[jax.Array]:
    """:func:`unpack_leaves` as one compiled call (fresh buffers): one transfer per dtype, not one per leaf."""
    return unpack_leaves(flats, layout)  # type: ignore[arg-type,return-value]  # the same slicing on jax arrays


class SACAgent:
    """SAC with twin critics, Polyak targets and automatic temperature, 1-D action in [low, high].

    Attributes: ``state`` (:class:`~fedcharge.learner.update.TrainState`: ``actor``, ``critic``,
    ``critic_target``, ``log_alpha``, the Adam states, the update key), ``act_key`` (the behaviour
    policy's noise), ``buffer`` (:class:`ReplayBuffer`), ``num_updates`` (gradient steps done so far),
    ``spec`` / ``hyper`` (what shapes the compiled update / its numbers), ``device`` (the
    ``jax.Device`` it computes on).
    """

    def __init__(self, obs_dim: int, action_low: float, action_high: float, cfg: SACConfig, seed: int = 0,
                 post_decision: PostDecisionModel | None = None, *, initialise: bool = True,
                 soc_value: SoCValue | None = None) -> None:
        """``initialise=False``: no initial networks (the caller loads a state next, :meth:`load`).
        ``soc_value``: the hybrid controller's correction network (``hybrid.enabled``), federated with the actor
        and critics (:mod:`fedcharge.learner.soc_value`)."""
        if cfg.critic == "post_decision" and post_decision is None:
            raise ValueError("sac.critic 'post_decision' needs the env's PostDecisionModel "
                             "(PostDecisionModel.for_env(env))")
        if cfg.critic == "post_decision" and cfg.reward_scale != 1.0:
            raise ValueError("sac.critic 'post_decision' computes the reward itself: it needs sac.reward_scale = 1")
        self.post_decision = post_decision if cfg.critic == "post_decision" else None
        self.obs_dim = int(obs_dim)
        self.action_low = float(action_low)
        self.action_high = float(action_high)
        self.cfg = cfg
        self.seed = int(seed)
        self.device = check_device(cfg.device)
        self.batch_size = int(cfg.batch_size)
        self.spec = update_spec(self.obs_dim, cfg, self.post_decision)
        with jax.default_device(self.device):  # float32 device scalars: passed to every call without conversion
            self.hyper = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32),
                                      hyper(self.action_low, self.action_high, cfg, self.post_decision))
        self._layout = (self.obs_dim, tuple(cfg.actor_hidden), tuple(cfg.critic_hidden),
                        self.post_decision is not None)
        self.state: TrainState = (initial_state(self.seed, self.obs_dim, cfg, self.post_decision is not None,
                                                self.device) if initialise else _template(*self._layout))
        with jax.default_device(self.device):
            self.act_key = jnp.array(_raw_key(agent_seeds(self.seed)[2]))
        self.buffer = ReplayBuffer(self.obs_dim, int(cfg.buffer_size))
        self.num_updates = 0
        self.soc_value = soc_value

    # ------------------------------------------------------------------ views
    @property
    def alpha(self) -> float:
        """Current temperature exp(log_alpha)."""
        return float(np.exp(np.asarray(self.state.log_alpha)))

    def set_alpha(self, alpha: float) -> None:
        """Set the temperature to ``alpha`` > 0 (its Adam state unchanged): e.g. a fresh agent fine-tuning a
        pretrained policy starts at the temperature that policy was trained at, not ``initial_alpha``."""
        if not (np.isfinite(alpha) and alpha > 0):
            raise ValueError(f"alpha must be positive and finite, got {alpha}")
        self.state = self.state._replace(log_alpha=jnp.array(np.log(alpha), dtype=jnp.float32))

    @property
    def actor(self) -> Params:
        """The actor's parameters (a pytree of jax arrays, :mod:`fedcharge.learner.networks`)."""
        return self.state.actor

    def _init_args(self) -> dict[str, Any]:
        return {
            "obs_dim": self.obs_dim,
            "action_low": self.action_low,
            "action_high": self.action_high,
            "cfg": self.cfg.model_dump(mode="json"),
            "seed": self.seed,
            "post_decision": self.post_decision.as_dict() if self.post_decision is not None else None,
            "soc_value": ({"hybrid": self.soc_value.cfg.model_dump(mode="json"), "seed": self.soc_value.seed}
                          if self.soc_value is not None else None),
        }

    def dims(self) -> dict[str, Any]:
        """What the constructor needs to rebuild these networks, as JSON-able values.

        ``obs_dim``, ``action_low`` / ``action_high`` (fractions of capacity per hour), the SAC
        config (``sac``: hidden sizes, critic kind, observation transform, ...) and the
        post-decision model (``None`` for the plain critic), the hybrid's correction network (``soc_value``:
        its settings and seed; ``None`` without one). :meth:`from_dims` inverts it.
        """
        init = self._init_args()
        return {"obs_dim": init["obs_dim"], "action_low": init["action_low"], "action_high": init["action_high"],
                "sac": init["cfg"], "post_decision": init["post_decision"], "soc_value": init["soc_value"]}

    @classmethod
    def from_dims(cls, dims: dict[str, Any], seed: int = 0) -> "SACAgent":
        """A fresh agent with the networks described by :meth:`dims` (no environment needed)."""
        pd = dims.get("post_decision")
        return cls(int(dims["obs_dim"]), float(dims["action_low"]), float(dims["action_high"]),
                   SACConfig.model_validate(dims["sac"]), seed=seed,
                   post_decision=PostDecisionModel.from_dict(pd) if pd else None,
                   soc_value=_soc_value(dims.get("soc_value")))

    def q_values(self, obs: np.ndarray, action: np.ndarray, target: bool = False) -> np.ndarray:
        """Q_k(s, a) of both critics (or their targets), obs (B, D) raw, action (B, 1) -> (2, B, 1).

        Post-decision critic: r(s, a) + (1 - last) W_k(post(s, a)) (:mod:`fedcharge.learner.post_decision`)."""
        o = jnp.asarray(np.asarray(obs, dtype=np.float32))
        a = jnp.asarray(np.asarray(action, dtype=np.float32))
        prep: Prepared | None = self.post_decision.prepare(o) if self.post_decision is not None else None
        net = self.state.critic_target if target else self.state.critic
        return np.asarray(q_values(net, obs_in(o, self.spec, self.hyper), a, self.spec, self.hyper, prep))

    # ------------------------------------------------------------------ acting
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Action(s) for observation(s): obs (D,) -> (1,), or (B, D) -> (B, 1), float32 in [low, high].

        Stochastic: a reparameterised sample (noise from the agent's acting key);
        deterministic: the squashed mean ``scale * tanh(mu) + bias``.
        """
        o = np.asarray(obs, dtype=np.float32)
        single = o.ndim == 1
        if single:
            o = o[None, :]
        if o.ndim != 2 or o.shape[1] != self.obs_dim:
            raise ValueError(f"obs must have shape ({self.obs_dim},) or (B, {self.obs_dim}), "
                             f"got {tuple(np.shape(obs))}")
        hp, transform = self.hyper, self.spec.obs_transform
        if deterministic:
            a = act_mean(self.state.actor, o, hp.actor, transform, hp.obs_clip)
        else:
            a, self.act_key = act_sample(self.state.actor, self.act_key, o, hp.actor, transform, hp.obs_clip)
        # tanh can round to exactly +-1 in float32; the affine map can then overshoot by an ulp
        out = np.clip(np.asarray(a), self.action_low, self.action_high).astype(np.float32)
        return out[0] if single else out

    def act_rows(self, obs: np.ndarray, agents: Sequence[SACAgent]) -> np.ndarray:
        """Deterministic actions for many agents at once: row i is ``agents[i].act(obs[i], deterministic=True)``
        bit for bit, every agent holding this agent's actor weights (a global model) with its own action box, in
        one compiled call. obs (B, D) -> (B,) float32."""
        o = np.asarray(obs, dtype=np.float32)
        n = len(agents)
        if o.ndim != 2 or o.shape != (n, self.obs_dim):
            raise ValueError(f"obs must have shape ({n}, {self.obs_dim}), got {tuple(o.shape)}")
        size = 1 << max(n - 1, 0).bit_length()  # padded to a power of two: one compilation per size, not per count
        pad = [agents[0]] * (size - n)
        specs = ActorSpec(*(np.array([np.float32(getattr(a.hyper.actor, f)) for a in [*agents, *pad]],
                                     dtype=np.float32) for f in ActorSpec._fields))  # type: ignore[arg-type]
        rows = np.concatenate([o, np.zeros((size - n, self.obs_dim), np.float32)]) if size > n else o
        hp = self.hyper
        a = np.asarray(act_mean_rows(self.state.actor, rows, specs, self.spec.obs_transform, hp.obs_clip))[:n]
        lows = np.array([a_.action_low for a_ in agents], dtype=np.float32)
        highs = np.array([a_.action_high for a_ in agents], dtype=np.float32)
        return np.clip(a, lows, highs).astype(np.float32)  # as act: tanh's +-1 may overshoot the box by an ulp

    # ------------------------------------------------------------------ learning
    def update(self, num_updates: int) -> dict[str, float]:
        """Do ``num_updates`` gradient steps on batches from the buffer (one compiled call).

        Returns the means over the steps of ``critic_loss``, ``actor_loss``, ``alpha`` (the
        temperature used in the step) and ``entropy`` (-mean log pi of the batch's fresh actions,
        normalised-action scale, comparable with ``target_entropy``);
        ``{}`` (no-op) when ``num_updates <= 0`` or ``len(buffer) < max(batch_size, learning_starts)``.
        """
        n = int(num_updates)
        if n <= 0 or len(self.buffer) < max(self.batch_size, int(self.cfg.learning_starts)):
            return {}
        data = self.buffer.device_rows(self.device)
        self.state, sums = update_many(self.state, self.hyper, data, np.int32(len(self.buffer)), np.int32(n),
                                       self.spec)
        # blocks until the steps are done (the next device_rows writes into data's memory)
        critic_loss, actor_loss, alpha, entropy = (np.asarray(sums, dtype=np.float64) / n).tolist()
        self.num_updates += n
        return {"critic_loss": critic_loss, "actor_loss": actor_loss, "alpha": alpha, "entropy": entropy}

    def sync_targets(self) -> None:
        """Hard copy critics -> target critics (e.g. a fresh agent that has just loaded global weights)."""
        self.state = self.state._replace(critic_target=jax.tree.map(jnp.copy, self.state.critic))

    # ------------------------------------------------------------------ federation weights
    def weight_shapes(self) -> dict[str, tuple[int, ...]]:
        """Keys and shapes of :meth:`get_weights`."""
        shapes = flat_shapes(self.state.actor, "actor.")
        for k in range(1, _NUM_CRITICS + 1):
            shapes.update(flat_shapes(self.state.critic, f"critic{k}."))
        if self.soc_value is not None:
            shapes.update(self.soc_value.weight_shapes())
        return shapes

    def get_weights(self) -> dict[str, np.ndarray]:
        """What is exchanged in federation: ONE flat dict of float32 numpy copies, in PyTorch's layout.

        Keys ``actor.<param>`` (``actor.trunk.0.weight`` (128, D) ... ``actor.mu.bias``,
        ``actor.log_std.bias``) and ``critic1.<param>``, ``critic2.<param>`` (``critic1.net.0.weight``
        (128, D+1) ... ``critic1.net.6.bias`` (1,)), in that order; then, with the hybrid's correction network,
        ``soc_value.net.<2i>.weight`` / ``.bias``.
        Targets, alpha, optimiser states and the buffers are not included (docs/model.md §6).
        """
        out = {f"actor.{n}": a for n, a in actor_to_flat(self.state.actor).items()}
        for k in range(_NUM_CRITICS):
            out.update({f"critic{k + 1}.{n}": a for n, a in critic_member_to_flat(self.state.critic, k).items()})
        if self.soc_value is not None:
            out.update(self.soc_value.get_weights())
        return out

    def set_weights(self, weights: dict[str, np.ndarray]) -> None:
        """Load actor + both critics from a :meth:`get_weights`-shaped dict.

        Targets, log_alpha, optimiser states and the buffer stay local (docs/model.md §6). Raises
        ``ValueError`` (and changes nothing) on missing or extra keys or a wrong shape.
        """
        expected = self.weight_shapes()
        missing = sorted(set(expected) - set(weights))
        extra = sorted(set(weights) - set(expected))
        if missing or extra:
            raise ValueError(f"set_weights: missing keys {missing}, unexpected keys {extra}")
        arrays: dict[str, np.ndarray] = {}
        for key, shape in expected.items():
            a = np.asarray(weights[key], dtype=np.float32)
            if a.shape != shape:
                raise ValueError(f"set_weights: {key} has shape {a.shape}, expected {shape}")
            arrays[key] = a
        strip = lambda prefix: {n[len(prefix):]: a for n, a in arrays.items() if n.startswith(prefix)}  # noqa: E731
        with jax.default_device(self.device):
            actor = actor_from_flat(strip("actor."), self.state.actor)
            critic = critic_from_flat([strip(f"critic{k + 1}.") for k in range(_NUM_CRITICS)], self.state.critic)
        self.state = self.state._replace(actor=actor, critic=critic)
        if self.soc_value is not None:
            self.soc_value.set_weights(arrays)

    # ------------------------------------------------------------------ full state
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume identically, as numpy copies (later training does not change it).

        ``init`` (constructor arguments), ``num_updates``, ``state`` (the leaves of the
        :class:`TrainState` pytree, in its order: networks, targets, log_alpha, the three Adam
        states, the update key), ``act_key`` and ``buffer`` (:meth:`ReplayBuffer.state_dict`).
        """
        return {
            "format": STATE_FORMAT,
            "init": self._init_args(),
            "num_updates": self.num_updates,
            "state": [np.array(leaf) for leaf in jax.tree.leaves(self.state)],
            "act_key": np.array(self.act_key),
            "buffer": self.buffer.state_dict(),
            "soc_value": self.soc_value.state_dict() if self.soc_value is not None else None,
        }

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict` (an agent built with the same obs_dim / config)."""
        init = d.get("init", {})
        if init and int(init["obs_dim"]) != self.obs_dim:
            raise ValueError(f"state is for obs_dim={init['obs_dim']}, this agent has {self.obs_dim}")
        leaves, treedef = jax.tree.flatten(_template(*self._layout))
        saved = list(d["state"])
        if len(saved) != len(leaves):
            raise ValueError(f"state holds {len(saved)} arrays, this agent's has {len(leaves)}")
        for i, (a, ref) in enumerate(zip(saved, leaves)):
            if tuple(np.shape(a)) != tuple(ref.shape) or np.asarray(a).dtype != ref.dtype:
                raise ValueError(f"state array {i} is {np.asarray(a).dtype}{tuple(np.shape(a))}, "
                                 f"this agent's is {ref.dtype}{tuple(ref.shape)}")
        flats, layout = pack_leaves(saved)
        with jax.default_device(self.device):
            self.state = jax.tree.unflatten(treedef, _unpack_on_device(jax.device_put(flats, self.device), layout))
            self.act_key = jnp.array(np.asarray(d["act_key"], dtype=np.uint32))
        self.buffer.load_state_dict(d["buffer"])
        self.num_updates = int(d.get("num_updates", 0))
        if (d.get("soc_value") is None) != (self.soc_value is None):
            raise ValueError("state and agent differ in having the hybrid's SoC-value network (hybrid.enabled)")
        if self.soc_value is not None:
            self.soc_value.load_state_dict(d["soc_value"])

    def save(self, path: str | os.PathLike[str] | BinaryIO) -> None:
        """Write :meth:`state_dict` as a NumPy ``.npz`` to a path or a binary file object."""
        d = self.state_dict()
        flats, layout = pack_leaves(d["state"])
        header = {"format": d["format"], "init": d["init"], "num_updates": d["num_updates"],
                  "buffer": {k: d["buffer"][k] for k in ("obs_dim", "capacity", "pos")},
                  "state_layout": [[dt, list(shape)] for dt, shape in layout]}
        arrays: dict[str, Any] = {"act_key": d["act_key"]}
        arrays |= {f"state_{dt}": a for dt, a in flats.items()}
        arrays |= {f"buffer_{k}": d["buffer"][k] for k in ("obs", "action", "reward", "next_obs", "terminated")}
        if (sv := d["soc_value"]) is not None:
            header["soc_value"] = {"leaves": len(sv["leaves"]), "pos": sv["pos"], "rng": sv["rng"]}
            arrays |= {f"soc_value_leaf_{i}": a for i, a in enumerate(sv["leaves"])} | {
                "soc_value_X": sv["X"], "soc_value_y": sv["y"]}
        arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
        if hasattr(path, "write"):
            np.savez(path, **arrays)
        else:
            with open(path, "wb") as f:
                np.savez(f, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike[str] | BinaryIO, config: SACConfig | None = None) -> "SACAgent":
        """An agent rebuilt from :meth:`save` (constructor arguments included in the file).

        ``config``: the run's SAC config. The state must have been saved with an equal one
        (else :class:`ConfigMismatchError` names the differing fields), and the agent then
        uses ``config`` itself, not the copy in the file. ``None``: the file's copy.
        A state of another learner (fedcharge 0.1's PyTorch ``torch.save`` file) raises
        :class:`LegacyStateError`.
        """
        name = getattr(path, "name", path)
        d = read_state(path)
        init = d["init"]
        saved = SACConfig.model_validate(init["cfg"])
        if config is not None:
            check_same_config(saved, config, f"agent state {name}")
        pd = init.get("post_decision")
        agent = cls(
            init["obs_dim"], init["action_low"], init["action_high"], config if config is not None else saved,
            init["seed"], post_decision=PostDecisionModel.from_dict(pd) if pd else None, initialise=False,
            soc_value=_soc_value(init.get("soc_value")),
        )
        agent.load_state_dict(d)
        return agent


class ConfigMismatchError(ValueError):
    """An agent's saved state was made with a SAC config other than the run's."""


class LegacyStateError(ValueError):
    """A state file written by another learner than this one (fedcharge 0.1's PyTorch learner)."""


#: SAC settings that say where and how the learner runs, not what it learns: a state saved under one
#: value resumes under another
RUNTIME_SETTINGS = ("device", "num_threads", "compile_cache")


def check_same_config(saved: SACConfig, run: SACConfig, what: str = "agent state") -> None:
    """Raise :class:`ConfigMismatchError` naming every field where ``saved`` and ``run`` differ
    (the :data:`RUNTIME_SETTINGS` aside)."""
    a, b = saved.model_dump(mode="json"), run.model_dump(mode="json")
    diff = [k for k in b if a.get(k) != b[k] and k not in RUNTIME_SETTINGS]
    if diff:
        fields = "; ".join(f"sac.{k}: saved {a.get(k)!r}, run {b[k]!r}" for k in diff)
        raise ConfigMismatchError(f"{what} was saved with another SAC config than the run's ({fields})")


def read_state(path: str | os.PathLike[str] | BinaryIO) -> dict[str, Any]:
    """The :meth:`SACAgent.state_dict` stored in a state file (without building an agent).

    Raises :class:`LegacyStateError` for fedcharge 0.1's PyTorch state (a ``torch.save`` zip), and
    ``ValueError`` for a file that is neither.
    """
    f: Any = path if hasattr(path, "read") else open(path, "rb")
    try:
        start = f.tell()
        if f.read(4) != b"PK\x03\x04":
            raise ValueError("not a fedcharge agent state (not a zip archive)")
        f.seek(start)
        try:
            z = np.load(f, allow_pickle=False)  # the zip's directory, read once
        except zipfile.BadZipFile as exc:
            raise ValueError(f"not a fedcharge agent state (a damaged zip archive: {exc})") from exc
        with z:
            return _state_from_npz(z)
    finally:
        if f is not path:
            f.close()


def _state_from_npz(z: Any) -> dict[str, Any]:
    """:func:`read_state`'s content of an opened ``.npz``."""
    if any(n.endswith("data.pkl") for n in z.files):
        raise LegacyStateError(
            "written by fedcharge 0.1's PyTorch learner (a torch.save file); this fedcharge learns with JAX and "
            "cannot continue it: train the run again, or finish it with fedcharge 0.1")
    if "header" not in z.files:
        raise ValueError("not a fedcharge agent state (no header)")
    header = json.loads(bytes(z["header"]).decode())
    if header.get("format") != STATE_FORMAT:
        raise ValueError(f"agent state of format {header.get('format')!r}, this learner reads {STATE_FORMAT!r}")
    layout: LeafLayout = tuple((str(dt), tuple(int(n) for n in shape)) for dt, shape in header["state_layout"])
    flats = {dt: z[f"state_{dt}"] for dt in dict.fromkeys(dt for dt, _ in layout)}
    for dt, a in flats.items():
        if a.dtype.name != dt or a.size != sum(math.prod(s) for d, s in layout if d == dt):
            raise ValueError(f"agent state's {dt} leaves: {a.dtype.name}{a.shape}, its header lists other ones")
    buffer = dict(header["buffer"]) | {k: z[f"buffer_{k}"] for k in
                                       ("obs", "action", "reward", "next_obs", "terminated")}
    soc_value = None
    if (sv := header.get("soc_value")) is not None:
        soc_value = {"leaves": [z[f"soc_value_leaf_{i}"] for i in range(int(sv["leaves"]))], "X": z["soc_value_X"],
                     "y": z["soc_value_y"], "pos": sv["pos"], "rng": sv["rng"]}
    return {"format": header["format"], "init": header["init"], "num_updates": header["num_updates"],
            "state": unpack_leaves(flats, layout), "act_key": z["act_key"], "buffer": buffer, "soc_value": soc_value}


def _soc_value(dims: dict[str, Any] | None) -> SoCValue | None:
    """The hybrid's correction network described by ``dims["soc_value"]`` (its settings and seed), or None."""
    if not dims:
        return None
    return SoCValue(HybridConfig.model_validate(dims["hybrid"]), seed=int(dims["seed"]))
