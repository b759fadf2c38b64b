"""Can a trained run's critic correct the MPC? Prints figures; not a test.

    python benchmarks/critic_correction.py RUN [--sessions 200] [--widths 0.05,0.15,0.3]

RUN: a trained run on the real CAISO file with the post-decision critic (e.g. the federated run of
``python benchmarks/quality.py --config configs/quality.yaml --modes federated``). On the first N of the run's
evaluation sessions per user type (the real evaluation days), beside ``mpc`` and ``policy``, it plays:

- ``qgreedy``: the action that maximises the run's critic, min over its twin Q(s, a) = r(s, a) + W(post(s, a)),
  over 41 actions across the whole action box (what the actor approximates);
- ``mpc+qW``: the MPC's action, replaced by the critic's best action within +-W of the action box's width
  around it where the critic rates that one higher (the MPC corrected by the learned value, no extra training).

Printed per user type: the share of optimal savings and the paired difference against the MPC (summed over the
sessions, as the evaluation's share), with a 95 % bootstrap interval over the sessions (1,000 resamples).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


class CriticGreedy:
    """The critic's best action over a grid (``mpc``: within ``width`` of the box around the MPC's action)."""

    causal = True

    def __init__(self, name: str, policy, mpc=None, width: float = 0.0, grid: int = 41) -> None:
        self.name, self.policy, self.mpc, self.width, self.grid = name, policy, mpc, width, grid

    def begin(self, session) -> None:
        self.agent = self.policy.policy_for(session.user_type)
        if self.mpc is not None:
            self.mpc.begin(session)

    def act(self, obs, ctx) -> float:
        lo, hi = float(self.agent.action_low), float(self.agent.action_high)
        if self.mpc is None:
            a0, cands = None, np.linspace(lo, hi, self.grid)
        else:
            a0 = float(self.mpc.act(obs, ctx))
            w = self.width * (hi - lo)
            cands = np.unique(np.clip(np.r_[a0, np.linspace(a0 - w, a0 + w, self.grid)], lo, hi))
        rows = np.repeat(np.asarray(obs, np.float32)[None], len(cands), 0)
        q = self.agent.q_values(rows, cands[:, None]).min(0)[:, 0]
        best = int(np.argmax(q))
        if a0 is not None and q[best] <= q[int(np.argmin(np.abs(cands - a0)))]:
            return a0
        return float(cands[best])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--sessions", type=int, default=200, help="the first N evaluation sessions per user type")
    ap.add_argument("--widths", default="0.05,0.15,0.3", help="half-widths of the correction, share of the box")
    args = ap.parse_args(argv)
    from fedcharge.cli.common import run_config
    from fedcharge.evaluation.controllers import make_reference_controller
    from fedcharge.evaluation.play import play_controllers
    from fedcharge.evaluation.runs import load_run_policy, load_run_prices
    from fedcharge.evaluation.sessions import evaluation_sessions

    cfg = run_config(args.run, None)
    prices = load_run_prices(cfg)
    sessions = {k: v[: args.sessions] for k, v in evaluation_sessions(cfg, prices, args.run).items()}
    policy = load_run_policy(args.run, cfg)
    ctrls = [make_reference_controller("mpc", cfg, prices), policy, CriticGreedy("qgreedy", policy)]
    for w in (float(x) for x in args.widths.split(",")):
        ctrls.append(CriticGreedy(f"mpc+q{w:g}", policy, make_reference_controller("mpc", cfg, prices), w))
    t0 = time.perf_counter()
    ps = play_controllers(cfg, prices, sessions, ctrls).per_session
    key = ["user_type", "session"]

    def reward(c: str):
        return ps[ps.controller == c].set_index(key)["reward"]

    u, o, m = reward("uncontrolled"), reward("optimal"), reward("mpc")
    rng = np.random.default_rng(0)
    print(f"\n== {args.run}: the first {args.sessions} evaluation sessions per type; share, and minus the MPC "
          "[95 % paired bootstrap]")
    for c in [c.name for c in ctrls]:
        r, cells = reward(c), []
        for ut in sessions:
            num, den = (r - m).loc[ut].to_numpy(), (o - u).loc[ut].to_numpy()
            boot = [num[i].sum() / den[i].sum() for i in (rng.integers(0, len(num), len(num)) for _ in range(1000))]
            cells.append(f"{ut} {(r - u).loc[ut].sum() / den.sum():.3f} {num.sum() / den.sum():+.3f} "
                         f"[{np.percentile(boot, 2.5):+.3f}, {np.percentile(boot, 97.5):+.3f}]")
        print(f"{c:10s}  " + "  |  ".join(cells))
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
