"""Soft Actor-Critic agent of one EV user (docs/model.md §5), the local learner of paper Algorithm 1.

One gradient step (:meth:`SACAgent._update_step`) reads top to bottom in CleanRL's order (the
paper's Algorithm 1 lists the temperature and the actor before the critics; docs/model.md §5):

1. critic target  y = r + gamma (1 - done) (min_k Qbar_k(s', a') - alpha log pi(a'|s')),  a' ~ pi(.|s')
2. critic loss    sum_k MSE(Q_k(s, a), y)  (or Huber, ``critic_loss: huber``) -> critic Adam step
3. actor loss     mean(alpha log pi(a~|s) - min_k Q_k(s, a~)),  a~ ~ pi(.|s) -> actor Adam step
4. temperature    -mean(log_alpha (log pi(a~|s) + target_entropy).detach()) -> alpha Adam step
5. Polyak         Qbar <- (1 - tau) Qbar + tau Q

With ``sac.critic: post_decision`` every Q_k above is r(s, a) + (1 - last) W_k(post(s, a)): the
step's reward and post-decision state are computed exactly (:mod:`fedcharge.learner.post_decision`)
and the networks W_k learn only what follows; the five steps are the same.

log pi is the log-density of the normalised action tanh(u) in (-1, 1) (Stable-Baselines3's
convention; see :mod:`fedcharge.learner.networks`), so the entropy and ``target_entropy``
(default -dim(A)) are on that scale whatever [a_min, a_max] is.

Speed (the update is dominated by per-op dispatch overhead at batch 128 / width 128, not by
FLOPs): the twin critics are one :class:`~fedcharge.learner.networks.TwinQNetwork` (one
``baddbmm`` per layer for both), each Adam step is one fused-kernel call
(:class:`~fedcharge.learner.optim.Adam`), the post-decision critic's action-independent part
is computed for all batches of a chunk at once, the
actor's loss back-propagates into the actor's parameters only (``torch.autograd.grad``), all
batch indices and all Gaussian noise of up to 256 updates are drawn in one op each,
and the Polyak update is one ``torch._foreach_lerp_``. Nothing is converted to Python numbers
inside the loop. :meth:`SACAgent.update` turns on flush-to-zero of denormal floats
(``torch.set_flush_denormal(True)``, a CPU flag of the calling thread, left on): Adam's moments
of dead ReLU units decay geometrically into the denormal range after ~1k steps, and denormal
arithmetic made the Adam step ~7x and a critic step ~1.7x slower (measured on a 2-core machine).
Values below 1.2e-38 become 0.

Randomness: network initialisation uses ``seed`` under a forked global RNG (the caller's global
torch RNG is untouched); policy noise comes from the agent's own ``torch.Generator`` and batch
indices from the buffer's, so a seeded agent fed the same transitions is bit-for-bit reproducible
(on the same machine and thread count), and :meth:`state_dict` carries both generator states.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import torch
from torch import Tensor

from fedcharge.config import ConfigError, SACConfig
from fedcharge.learner.buffer import ReplayBuffer
from fedcharge.learner.networks import Actor, TwinQNetwork
from fedcharge.learner.optim import adam
from fedcharge.learner.post_decision import PostDecisionBatch, PostDecisionModel

ACTION_DIM = 1
_STATE_VERSION = 1
_CHUNK = 256  # updates whose batches are drawn at once (bounds the memory of one draw)


def set_num_threads(n: int | None) -> int:
    """Set torch's intra-op thread count (``None``: leave it); returns the previous count.

    One thread is usually fastest for these small networks when several agents share a machine.
    """
    prev = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(int(n))
    return prev


def _derive_seeds(seed: int, n: int) -> list[int]:
    """``n`` independent 63-bit seeds from one integer seed."""
    state = np.random.SeedSequence(int(seed)).generate_state(n, dtype=np.uint64)
    return [int(s >> np.uint64(1)) for s in state]



def check_device(name: str) -> torch.device:
    """The torch device ``name`` (``sac.device``), refused (:class:`ConfigError`) where this torch build
    cannot use it: a CUDA device without a CUDA build or GPU, an index past the GPUs, MPS off a Mac."""
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"sac.device = {name!r}, but this torch build has no usable CUDA device "
                              f"(torch {torch.__version__}): use sac.device: cpu, or install a CUDA build of torch")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(f"sac.device = {name!r}, but this machine has {torch.cuda.device_count()} CUDA "
                              f"device(s) (cuda:0..cuda:{torch.cuda.device_count() - 1})")
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"sac.device = {name!r}, but MPS is not available here (torch {torch.__version__})")
    return device

class SACAgent:
    """SAC with twin critics, Polyak targets and automatic temperature, 1-D action in [low, high].

    Attributes: ``actor`` (:class:`Actor`), ``critic`` / ``critic_target`` (:class:`TwinQNetwork`,
    both critics stacked), ``log_alpha`` (0-d tensor), ``buffer`` (:class:`ReplayBuffer`),
    ``generator`` (policy noise), ``num_updates`` (gradient steps done so far).
    """

    def __init__(self, obs_dim: int, action_low: float, action_high: float, cfg: SACConfig, seed: int = 0,
                 post_decision: PostDecisionModel | None = None) -> None:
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
        self.gamma = float(cfg.gamma)
        self.tau = float(cfg.tau)
        self.batch_size = int(cfg.batch_size)
        self.target_entropy = float(cfg.target_entropy) if cfg.target_entropy is not None else -float(ACTION_DIM)
        # learner-side options (defaults: the paper's plain SAC)
        self.reward_scale = float(getattr(cfg, "reward_scale", 1.0))
        self.obs_transform = str(getattr(cfg, "obs_transform", "none"))
        self.obs_clip = float(getattr(cfg, "obs_clip", 5.0))
        self.critic_loss_kind = str(getattr(cfg, "critic_loss", "mse"))
        self.huber_delta = float(getattr(cfg, "huber_delta", 1.0))

        init_seed, noise_seed, buffer_seed = _derive_seeds(self.seed, 3)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(init_seed)
            self.actor = Actor(
                self.obs_dim, self.action_low, self.action_high, cfg.actor_hidden,
                (float(cfg.log_std_bounds[0]), float(cfg.log_std_bounds[1])),
            ).to(self.device)
            # post_decision: the networks are W_k(post-decision state), no action input
            critic_action_dim = 0 if self.post_decision is not None else ACTION_DIM
            self.critic = TwinQNetwork(self.obs_dim, cfg.critic_hidden, critic_action_dim).to(self.device)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic_target.requires_grad_(False)
        self.log_alpha = torch.tensor(float(np.log(cfg.initial_alpha)), device=self.device, requires_grad=True)

        self._actor_params: list[Tensor] = list(self.actor.parameters())
        self._critic_params: list[Tensor] = list(self.critic.parameters())
        self._target_params: list[Tensor] = list(self.critic_target.parameters())
        self.actor_opt = adam(self._actor_params, cfg.lr_actor)
        self.critic_opt = adam(self._critic_params, cfg.lr_critic)
        self.alpha_opt = adam([self.log_alpha], cfg.lr_alpha)

        self.generator = torch.Generator(device=self.device).manual_seed(noise_seed)
        self.buffer = ReplayBuffer(self.obs_dim, int(cfg.buffer_size), seed=buffer_seed)
        self.num_updates = 0

    # ------------------------------------------------------------------ views




    @property
    def alpha(self) -> float:
        """Current temperature exp(log_alpha)."""
        return float(self.log_alpha.detach().exp())

    def _init_args(self) -> dict[str, Any]:
        return {
            "obs_dim": self.obs_dim,
            "action_low": self.action_low,
            "action_high": self.action_high,
            "cfg": self.cfg.model_dump(mode="json"),
            "seed": self.seed,
            "post_decision": self.post_decision.as_dict() if self.post_decision is not None else None,
        }

    def dims(self) -> dict[str, Any]:
        """What the constructor needs to rebuild these networks, as JSON-able values.

        ``obs_dim``, ``action_low`` / ``action_high`` (fractions of capacity per hour), the SAC
        config (``sac``: hidden sizes, critic kind, observation transform, ...) and the
        post-decision model (``None`` for the plain critic). :meth:`from_dims` inverts it.
        """
        init = self._init_args()
        return {"obs_dim": init["obs_dim"], "action_low": init["action_low"], "action_high": init["action_high"],
                "sac": init["cfg"], "post_decision": init["post_decision"]}

    @classmethod
    def from_dims(cls, dims: dict[str, Any], seed: int = 0) -> "SACAgent":
        """A fresh agent with the networks described by :meth:`dims` (no environment needed)."""
        pd = dims.get("post_decision")
        return cls(int(dims["obs_dim"]), float(dims["action_low"]), float(dims["action_high"]),
                   SACConfig.model_validate(dims["sac"]), seed=seed,
                   post_decision=PostDecisionModel.from_dict(pd) if pd else None)

    # ------------------------------------------------------------------ input transforms
    def _obs_in(self, o: Tensor) -> Tensor:
        """The observation the networks see (``cfg.obs_transform``; identity for the paper's "none").

        Stateless, so an agent rebuilt from the config (evaluation, federation) applies the same
        transform; the buffer keeps raw observations.
        """
        mode = self.obs_transform
        if mode == "none":
            return o
        if mode == "symlog":
            return torch.sign(o) * torch.log1p(o.abs())
        return o.clamp(-self.obs_clip, self.obs_clip)

    def q_values(self, net: TwinQNetwork, obs_in: Tensor, obs: Tensor | None, action: Tensor,
                 prepared: Any = None, stepped: tuple[Tensor, Tensor] | None = None) -> Tensor:
        """Q_k(s, a) of every member of ``net`` (the critic or its target), shape (K, B, 1).

        ``obs_in`` is the transformed observation (:meth:`_obs_in`) and ``obs`` the raw one, both
        (B, D); ``action`` (B, 1). Plain critic (``sac.critic: q``, the paper): ``net(obs_in, a)``.
        ``post_decision``: r(s, a) + (1 - last) W_k(post(s, a)), see
        :mod:`fedcharge.learner.post_decision`; ``prepared`` (``post_decision.prepare(obs)``)
        saves recomputing the action-independent part for a second action on the same batch, and
        ``stepped`` (``post_decision.step(prepared, action)``: reward, SoC') the step itself.
        """
        model = self.post_decision
        if model is None:
            return net(obs_in, action)
        prep = prepared
        if prep is None:
            assert obs is not None, "the post-decision critic reads the raw observation"
            prep = model.prepare(obs)
        reward, soc_next = stepped if stepped is not None else model.step(prep, action)
        post_in = obs_in.clone()  # the post-decision state: SoC_t replaced by SoC_{t+1}
        post_in[:, model.soc_index : model.soc_index + 1] = self._obs_in(soc_next)
        return torch.addcmul(reward.unsqueeze(0), (1.0 - prep.last).unsqueeze(0), net(post_in, action[:, :0]))

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Action(s) for observation(s): obs (D,) -> (1,), or (B, D) -> (B, 1), float32 in [low, high].

        Stochastic: a reparameterised sample (noise from the agent's generator);
        deterministic: the squashed mean ``scale * tanh(mu) + bias``.
        """
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        single = o.ndim == 1
        if single:
            o = o.unsqueeze(0)
        if o.ndim != 2 or o.shape[1] != self.obs_dim:
            raise ValueError(f"obs must have shape ({self.obs_dim},) or (B, {self.obs_dim}), "
                             f"got {tuple(np.shape(obs))}")
        o = self._obs_in(o)
        if deterministic:
            a = self.actor.mean_action(o)
        else:
            noise = torch.randn(o.shape[0], ACTION_DIM, generator=self.generator, device=self.device)
            a = self.actor.sample(o, noise)
        # tanh can round to exactly +-1 in float32; the affine map can then overshoot by an ulp
        out = a.clamp_(self.action_low, self.action_high).cpu().numpy()
        return out[0] if single else out

    # ------------------------------------------------------------------ learning
    def update(self, num_updates: int) -> dict[str, float]:
        """Do ``num_updates`` gradient steps on batches from the buffer.

        Returns the means over the steps of ``critic_loss``, ``actor_loss``, ``alpha`` (the
        temperature used in the step) and ``entropy`` (-mean log pi of the batch's fresh actions,
        normalised-action scale, comparable with ``target_entropy``);
        ``{}`` (no-op) when ``num_updates <= 0`` or ``len(buffer) < max(batch_size, learning_starts)``.
        """
        n = int(num_updates)
        torch.set_flush_denormal(True)  # see module docstring: denormal Adam moments are ~5x slower
        if n <= 0 or len(self.buffer) < max(self.batch_size, int(self.cfg.learning_starts)):
            return {}
        stats = torch.empty(n, 4, device=self.device)
        for start in range(0, n, _CHUNK):
            m = min(_CHUNK, n - start)
            # all batches and all noise of the chunk in one op each
            rows = self.buffer.sample_rows(m, self.batch_size).to(self.device)  # (m, B, W)
            f = self.buffer.split(rows)
            obs, act, rew, nobs, term = f["obs"], f["action"], f["reward"], f["next_obs"], f["terminated"]
            obs_in, nobs_in = self._obs_in(obs), self._obs_in(nobs)
            if self.reward_scale != 1.0:
                rew = rew * self.reward_scale
            # noise[i, 0]: for a' ~ pi(.|s') in the target; noise[i, 1]: for a~ ~ pi(.|s) in the actor loss
            noise = torch.randn(m, 2, self.batch_size, ACTION_DIM, generator=self.generator, device=self.device)
            # post-decision critic: the known part of every batch's steps, in one go
            post = (PostDecisionBatch.for_batches(self.post_decision, obs, act, nobs)
                    if self.post_decision is not None else None)
            for i in range(m):
                stats[start + i] = self._update_step(
                    obs_in[i], act[i], rew[i], nobs_in[i], term[i], noise[i, 0], noise[i, 1],
                    post.batch(i) if post is not None else None,
                )
        self.num_updates += n
        critic_loss, actor_loss, alpha, entropy = stats.mean(dim=0).tolist()
        return {"critic_loss": critic_loss, "actor_loss": actor_loss, "alpha": alpha, "entropy": entropy}

    def _update_step(
        self,
        obs: Tensor,
        action: Tensor,
        reward: Tensor,
        next_obs: Tensor,
        terminated: Tensor,
        noise_next: Tensor,
        noise_now: Tensor,
        post: PostDecisionBatch | None = None,
    ) -> Tensor:
        """One SAC gradient step on a batch.

        Shapes: ``obs``/``next_obs`` (B, D), transformed by :meth:`_obs_in`; ``action``, ``reward``,
        ``terminated``, ``noise_next``, ``noise_now`` (B, 1); ``post``: the post-decision critic's
        known part of the batch's steps (:class:`PostDecisionBatch`). Returns the detached stats
        ``[critic_loss, actor_loss, alpha, entropy]`` as a (4,) tensor.
        """
        alpha = self.log_alpha.detach().exp()  # ()

        # (1) critic target, no gradient
        with torch.no_grad():
            next_action, next_log_prob = self.actor(next_obs, noise_next)  # (B, 1), (B, 1)
            q_next = self.q_values(self.critic_target, next_obs, None, next_action,
                                   post and post.next).amin(dim=0)  # min_k Qbar_k
            y = reward + self.gamma * (1.0 - terminated) * (q_next - alpha * next_log_prob)  # (B, 1)

        # (2) critic loss: MSE(Q1, y) + MSE(Q2, y)  (Huber instead of MSE with critic_loss=huber)
        q = self.q_values(self.critic, obs, None, action, post and post.now, post and post.stored)  # (2, B, 1)
        critic_loss = self._regression_loss(q, y).mean(dim=(1, 2)).sum()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        # (3) actor loss, gradient into the actor's parameters only
        new_action, log_prob = self.actor(obs, noise_now)  # (B, 1), (B, 1)
        # (B, 1), critics just updated
        q_pi = self.q_values(self.critic, obs, None, new_action, post and post.now).amin(dim=0)
        actor_loss = (alpha * log_prob - q_pi).mean()
        grads = torch.autograd.grad(actor_loss, self._actor_params)
        for p, g in zip(self._actor_params, grads):
            p.grad = g
        self.actor_opt.step()

        # (4) temperature
        log_prob = log_prob.detach()
        alpha_loss = -(self.log_alpha * (log_prob + self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_opt.step()

        # (5) Polyak averaging of the target critics
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._critic_params, self.tau)

        return torch.stack([critic_loss.detach(), actor_loss.detach(), alpha, -log_prob.mean()])

    def _regression_loss(self, q: Tensor, y: Tensor) -> Tensor:
        """Elementwise critic loss, q (2, B, 1) against y (B, 1): (q - y)^2 (mse), or Huber with
        delta d of e = q - y: e^2 / 2 for |e| <= d, d (|e| - d / 2) beyond (torch's ``huber_loss``)."""
        if self.critic_loss_kind == "huber":
            return torch.nn.functional.huber_loss(q, y.expand_as(q), reduction="none", delta=self.huber_delta)
        return (q - y).square()

    def sync_targets(self) -> None:
        """Hard copy critics -> target critics (e.g. a fresh agent that has just loaded global weights)."""
        with torch.no_grad():
            torch._foreach_copy_(self._target_params, self._critic_params)

    # ------------------------------------------------------------------ federation weights
    def weight_shapes(self) -> dict[str, tuple[int, ...]]:
        """Keys and shapes of :meth:`get_weights`."""
        shapes = {f"actor.{n}": tuple(p.shape) for n, p in self.actor.named_parameters()}
        member = self.critic.member_shapes()
        for k in (1, 2):
            shapes.update({f"critic{k}.{n}": s for n, s in member.items()})
        return shapes

    def get_weights(self) -> dict[str, np.ndarray]:
        """What is exchanged in federation: ONE flat dict of float32 numpy copies.

        Keys ``actor.<param>`` (``actor.trunk.0.weight`` ... ``actor.mu.bias``, ``actor.log_std.bias``)
        and ``critic1.<param>``, ``critic2.<param>`` in :class:`QNetwork` layout
        (``critic1.net.0.weight`` (128, D+1) ... ``critic1.net.6.bias`` (1,)).
        Targets, alpha, optimiser states and the buffer are not included (docs/model.md §6).
        """
        out: dict[str, np.ndarray] = {}
        for n, p in self.actor.named_parameters():
            out[f"actor.{n}"] = np.array(p.detach().cpu().numpy(), dtype=np.float32, copy=True)
        for k in (0, 1):
            for n, t in self.critic.member_state(k).items():
                out[f"critic{k + 1}.{n}"] = np.ascontiguousarray(t.cpu().numpy(), dtype=np.float32).copy()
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
        with torch.no_grad():
            for n, p in self.actor.named_parameters():
                p.copy_(torch.from_numpy(arrays[f"actor.{n}"]))
            for k in (0, 1):
                prefix = f"critic{k + 1}."
                self.critic.load_member(
                    k, {n[len(prefix):]: torch.from_numpy(a) for n, a in arrays.items() if n.startswith(prefix)}
                )

    # ------------------------------------------------------------------ full state
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume identically (copies; later training does not change it).

        Networks, targets, the three optimisers, log_alpha, the buffer's filled part, both RNG
        states (policy noise and batch sampling), the update counter and the constructor arguments.
        """
        state = {
            "version": _STATE_VERSION,
            "init": self._init_args(),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(),
            "generator": self.generator.get_state(),
            "num_updates": self.num_updates,
        }
        state = copy.deepcopy(state)
        state["buffer"] = self.buffer.state_dict()  # already copies
        return state

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict` (an agent built with the same obs_dim / config)."""
        init = d.get("init", {})
        if init and int(init["obs_dim"]) != self.obs_dim:
            raise ValueError(f"state is for obs_dim={init['obs_dim']}, this agent has {self.obs_dim}")
        self.actor.load_state_dict(d["actor"])
        self.critic.load_state_dict(d["critic"])
        self.critic_target.load_state_dict(d["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(torch.as_tensor(d["log_alpha"]))
        self.actor_opt.load_state_dict(d["actor_opt"])
        self.critic_opt.load_state_dict(d["critic_opt"])
        self.alpha_opt.load_state_dict(d["alpha_opt"])
        self.generator.set_state(torch.as_tensor(d["generator"]))
        self.buffer.load_state_dict(d["buffer"])
        self.num_updates = int(d.get("num_updates", 0))

    def save(self, path: str | os.PathLike[str] | BinaryIO) -> None:
        """``torch.save`` of :meth:`state_dict` to a path or a binary file object (numpy arrays
        stored as tensors, so loading needs no pickle)."""
        torch.save(_to_torch(self.state_dict()), path if hasattr(path, "write") else Path(path))

    @classmethod
    def load(cls, path: str | os.PathLike[str] | BinaryIO, config: SACConfig | None = None) -> "SACAgent":
        """An agent rebuilt from :meth:`save` (constructor arguments included in the file).

        ``config``: the run's SAC config. The state must have been saved with an equal one
        (else :class:`ConfigMismatchError` names the differing fields), and the agent then
        uses ``config`` itself, not the copy in the file. ``None``: the file's copy.
        """
        src = path if hasattr(path, "read") else Path(path)
        d = _to_numpy_buffer(torch.load(src, map_location="cpu", weights_only=True))
        init = d["init"]
        saved = SACConfig.model_validate(init["cfg"])
        if config is not None:
            check_same_config(saved, config, f"agent state {getattr(src, 'name', src)}")
        pd = init.get("post_decision")
        agent = cls(
            init["obs_dim"], init["action_low"], init["action_high"], config if config is not None else saved,
            init["seed"], post_decision=PostDecisionModel.from_dict(pd) if pd else None,
        )
        agent.load_state_dict(d)
        return agent


class ConfigMismatchError(ValueError):
    """An agent's saved state was made with a SAC config other than the run's."""


def check_same_config(saved: SACConfig, run: SACConfig, what: str = "agent state") -> None:
    """Raise :class:`ConfigMismatchError` naming every field where ``saved`` and ``run`` differ."""
    a, b = saved.model_dump(mode="json"), run.model_dump(mode="json")
    diff = [k for k in b if a.get(k) != b[k]]
    if diff:
        fields = "; ".join(f"sac.{k}: saved {a.get(k)!r}, run {b[k]!r}" for k in diff)
        raise ConfigMismatchError(f"{what} was saved with another SAC config than the run's ({fields})")


def _to_torch(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, dict):
        return {k: _to_torch(v) for k, v in obj.items()}
    return obj


def _to_numpy_buffer(d: dict[str, Any]) -> dict[str, Any]:
    buf = d.get("buffer")
    if isinstance(buf, dict):
        d["buffer"] = {k: (v.numpy() if isinstance(v, Tensor) and k != "generator" else v) for k, v in buf.items()}
    return d
