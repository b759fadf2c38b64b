"""Local part of paper Algorithm 1: play episodes, store them, update (env-agnostic).

Works with any gymnasium env with a ``Box`` observation and a 1-D ``Box`` action.

What is stored: the action the agent *sent* (its squashed sample, clipped to the action box),
not the action the environment applied after projecting it onto what the battery can take.
SAC's critic learns Q(s, a) of the policy's own action; the projection is part of the
environment's dynamics (its reward and next SoC already reflect it), and storing the projected
action would teach the critic about actions the actor cannot tell apart from the ones it chose.
*Terminated* (the EV departs) is stored as ``done``; a *truncation* ends the episode but the
critic target still bootstraps through it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from fedcharge import metrics as M
from fedcharge.learner.sac import SACAgent
from fedcharge.learner.soc_value import train_soc_value_round
from fedcharge.mdp import REWARD_PARTS


@dataclass
class EpisodeStats:
    """Sums over one episode: the reward and its parts (:data:`fedcharge.mdp.REWARD_PARTS`, read as
    attributes too: ``stats.reward_price``; 0 where the env's ``info`` does not report them)."""

    reward: float
    steps: int
    terminated: bool
    parts: dict[str, float] = field(default_factory=lambda: dict.fromkeys(REWARD_PARTS, 0.0))

    def __getattr__(self, name: str) -> float:
        parts = self.__dict__.get("parts", {})
        if name in parts:
            return float(parts[name])
        raise AttributeError(name)

    def as_dict(self) -> dict[str, Any]:
        """reward, the parts, steps, terminated (flat)."""
        return {"reward": self.reward, **self.parts, "steps": self.steps, "terminated": self.terminated}


def run_episodes(
    agent: SACAgent,
    env: gym.Env,
    num_episodes: int,
    rng: np.random.Generator,
    deterministic: bool = False,
    store: bool = True,
    reset_options: dict[str, Any] | None = None,
) -> list[EpisodeStats]:
    """Play ``num_episodes`` full episodes with ``agent`` in ``env``.

    Each episode is reset with ``seed`` drawn from ``rng`` (and ``reset_options`` if given, e.g.
    ``{"session": s}``). With ``store`` the transitions (obs, action sent clipped to the box,
    reward, next_obs, terminated) go into ``agent.buffer``, one ``add_batch`` per episode.
    Returns per-episode sums of the reward and of ``info``'s parts (:data:`~fedcharge.mdp.REWARD_PARTS`).
    """
    box = env.action_space
    assert isinstance(box, gym.spaces.Box), f"a continuous (Box) action space is needed, got {box}"
    low = np.asarray(box.low, dtype=np.float32).reshape(-1)
    high = np.asarray(box.high, dtype=np.float32).reshape(-1)
    out: list[EpisodeStats] = []
    for _ in range(int(num_episodes)):
        seed = int(rng.integers(0, 2**31 - 1))
        obs, _info = env.reset(seed=seed, options=reset_options)
        obs_l: list[np.ndarray] = []
        act_l: list[np.ndarray] = []
        rew_l: list[float] = []
        nobs_l: list[np.ndarray] = []
        term_l: list[bool] = []
        parts = dict.fromkeys(REWARD_PARTS, 0.0)
        total = 0.0
        terminated = truncated = False
        steps = 0
        while not (terminated or truncated):
            action = np.clip(agent.act(obs, deterministic=deterministic), low, high).astype(np.float32)
            next_obs, reward, terminated, truncated, info = env.step(action)
            reward = float(reward)
            steps += 1
            total += reward
            for k in REWARD_PARTS:
                if k in info:
                    parts[k] += float(info[k])
            if store:
                obs_l.append(np.asarray(obs, dtype=np.float32))
                act_l.append(action)
                rew_l.append(reward)
                nobs_l.append(np.asarray(next_obs, dtype=np.float32))
                term_l.append(bool(terminated))
            obs = next_obs
        if store and obs_l:
            agent.buffer.add_batch(np.stack(obs_l), np.stack(act_l), np.asarray(rew_l), np.stack(nobs_l),
                                   np.asarray(term_l))
        out.append(EpisodeStats(total, steps, bool(terminated), parts))
    return out


def train_round(agent: SACAgent, env: gym.Env, episodes: int, rng: np.random.Generator) -> dict[str, float]:
    """One local round: play ``episodes`` episodes (stored), then ``round(updates_per_step * steps)`` updates.

    Returns episode means of ``reward``, its parts (:data:`~fedcharge.mdp.REWARD_PARTS`) and ``steps``; the
    update means ``critic_loss``, ``actor_loss``, ``alpha``, ``entropy``; ``updates`` (gradient steps done
    this round) and ``num_examples`` (transitions collected this round: FedAvg's sample weight). Before
    learning starts (``updates == 0``) the losses and entropy are reported as 0.0 and ``alpha`` as the current
    temperature, so every round reports the same keys. With the hybrid's correction network
    (``agent.soc_value``, ``hybrid.enabled``) its round follows
    (:func:`~fedcharge.learner.soc_value.train_soc_value_round`: ``soc_value_loss``, ``soc_value_samples``).
    """
    stats = run_episodes(agent, env, episodes, rng, deterministic=False, store=True)
    steps = int(sum(s.steps for s in stats))
    n_updates = int(round(agent.cfg.updates_per_step * steps))
    losses = agent.update(n_updates)
    n = max(len(stats), 1)
    out: dict[str, float] = {m.key: sum(getattr(s, m.key) for s in stats) / n for m in M.REWARDS}
    out |= {
        M.STEPS.key: steps / n,
        M.CRITIC_LOSS.key: losses.get("critic_loss", 0.0),
        M.ACTOR_LOSS.key: losses.get("actor_loss", 0.0),
        M.ALPHA.key: losses.get("alpha", agent.alpha),
        "entropy": losses.get("entropy", 0.0),
        "updates": float(n_updates if losses else 0),
        "num_examples": float(steps),
    }
    if agent.soc_value is not None:  # the hybrid controller's correction, on the EV's own sessions too
        out |= train_soc_value_round(agent.soc_value, env, rng)
    return out
