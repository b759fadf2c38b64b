"""A first probe of a residual policy on the MPC's action: SAC learns a bounded correction. Prints figures; not a
test, and not the federated controller (each user type's agent trains alone, with the plain critic).

    python benchmarks/residual_probe.py RUN [--rounds 80] [--width 0.25] [--sessions 200]

RUN: a trained run on the real CAISO file (its config, prices and evaluation sessions; e.g. the federated run of
``python benchmarks/quality.py --config configs/quality.yaml --modes federated``). For each of the run's user
types an agent trains for ``rounds`` x ``federation.episodes_per_round`` episodes on the run's training sessions
in an environment whose state adds the MPC's action (over a_max) and whose action is a correction within
+-``width`` of the action box's width, added to the MPC's action and clipped to the box. The critic is
``sac.critic: q``: the post-decision critic reads the reward off the observation for the action itself, not
for a correction. On the first N evaluation sessions per user type (the real evaluation days), the MPC and the
MPC plus the learned correction are scored: the share of optimal savings and the paired difference, with a
95 % bootstrap interval over the sessions (1,000 resamples).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class ResidualEnv(gym.Wrapper):
    """The environment with the MPC's action in the state and a correction of it as the action."""

    def __init__(self, env, mpc, width: float) -> None:
        super().__init__(env)
        self.mpc = mpc
        self.lo, self.hi = float(env.action_space.low[0]), float(env.action_space.high[0])
        self.w = width * (self.hi - self.lo)
        self.observation_space = spaces.Box(-np.inf, np.inf, (env.observation_space.shape[0] + 1,), np.float32)
        self.action_space = spaces.Box(np.float32(-self.w), np.float32(self.w), (1,), np.float32)
        self.a_mpc = 0.0

    def _with_mpc(self, obs):
        from fedcharge.evaluation.controllers import StepContext  # beside the evaluation imports of main()

        env = self.env.unwrapped
        done = env.session is None or env._k >= env.session.duration_h
        self.a_mpc = 0.0 if done else float(self.mpc.act(obs, StepContext(env.session, env._k, env.soc)))
        return np.r_[obs, self.a_mpc / self.hi].astype(np.float32)

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        self.mpc.begin(self.env.unwrapped.session)
        return self._with_mpc(obs), info

    def step(self, action):
        applied = float(np.clip(self.a_mpc + float(np.asarray(action).reshape(-1)[0]), self.lo, self.hi))
        obs, reward, terminated, truncated, info = self.env.step(np.array([applied]))
        return self._with_mpc(obs), reward, terminated, truncated, info


class Residual:
    """The MPC's action plus the agent's correction (deterministic), clipped to the battery's box."""

    name, causal = "mpc+residual", True

    def __init__(self, agents, mpc, cfg) -> None:
        self.agents, self.mpc, self.lo, self.hi = agents, mpc, cfg.battery.a_min, cfg.battery.a_max

    def begin(self, session) -> None:
        self.agent = self.agents[session.user_type]
        self.mpc.begin(session)

    def act(self, obs, ctx) -> float:
        a0 = float(self.mpc.act(obs, ctx))
        d = float(self.agent.act(np.r_[obs, a0 / self.hi].astype(np.float32), deterministic=True)[0])
        return float(np.clip(a0 + d, self.lo, self.hi))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--rounds", type=int, default=80)
    ap.add_argument("--width", type=float, default=0.25, help="the correction's half-width, share of the box")
    ap.add_argument("--sessions", type=int, default=200, help="the first N evaluation sessions per user type")
    args = ap.parse_args(argv)
    from fedcharge.agent_setup import RunResources
    from fedcharge.cli.common import run_config
    from fedcharge.evaluation.controllers import make_reference_controller
    from fedcharge.evaluation.play import play_controllers
    from fedcharge.evaluation.runs import load_run_prices
    from fedcharge.evaluation.sessions import evaluation_sessions
    from fedcharge.learner import SACAgent
    from fedcharge.learner.rollout import train_round

    cfg = run_config(args.run, None)
    cfg = cfg.model_copy(update={"sac": cfg.sac.model_copy(update={"critic": "q"})})
    prices = load_run_prices(cfg)
    resources = RunResources(cfg, prices)
    agents, t0 = {}, time.perf_counter()
    for i, user_type in enumerate(cfg.federation.agents):
        env = ResidualEnv(resources.env(user_type, "train"), make_reference_controller("mpc", cfg, prices), args.width)
        agent = SACAgent(env.observation_space.shape[0], -env.w, env.w, cfg.sac, seed=100 + i)
        rng = np.random.default_rng(100 + i)
        for _ in range(args.rounds):
            out = train_round(agent, env, cfg.federation.episodes_per_round, rng)
        print(f"{user_type}: trained, {time.perf_counter() - t0:.0f} s; last round: reward {out['reward']:.3f}, "
              f"critic loss {out['critic_loss']:.3f}, alpha {out['alpha']:.4f}", flush=True)
        agents[user_type] = agent
    sessions = {k: v[: args.sessions] for k, v in evaluation_sessions(cfg, prices, args.run).items()}
    ctrls = [make_reference_controller("mpc", cfg, prices), Residual(agents, make_reference_controller("mpc", cfg,
                                                                                                         prices), cfg)]
    ps = play_controllers(cfg, prices, sessions, ctrls).per_session
    key = ["user_type", "session"]

    def reward(c: str):
        return ps[ps.controller == c].set_index(key)["reward"]

    u, o, m, h = reward("uncontrolled"), reward("optimal"), reward("mpc"), reward("mpc+residual")
    rng = np.random.default_rng(0)
    print(f"\n== {args.run}: {args.rounds} rounds, correction +-{args.width:g} of the box; the first {args.sessions} "
          "evaluation sessions per type")
    for user_type in sessions:
        num, den = (h - m).loc[user_type].to_numpy(), (o - u).loc[user_type].to_numpy()
        boot = [num[i].sum() / den[i].sum() for i in (rng.integers(0, len(num), len(num)) for _ in range(1000))]
        print(f"{user_type}: MPC {(m - u).loc[user_type].sum() / den.sum():.3f}, MPC + residual "
              f"{(h - u).loc[user_type].sum() / den.sum():.3f}, difference {num.sum() / den.sum():+.3f} "
              f"[{np.percentile(boot, 2.5):+.3f}, {np.percentile(boot, 97.5):+.3f}]")
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
