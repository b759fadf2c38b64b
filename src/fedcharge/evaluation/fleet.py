"""Evaluating a fleet: every EV on sessions of its own habits, with its own battery.

In a fleet with personal variation (``fleet.*``, :mod:`fedcharge.fleet`) no two EVs share a model,
so each EV is scored alone: EV i plays ``evaluation.sessions_per_client`` sessions drawn on evaluation
days from its own habits (seed ``[evaluation.seed, 10_000 + i]``), every controller built from the
EV's own config (its battery in the env, the LP and the MPC), the policy as the global model (``local``
runs: the EV's own upload) in an agent with the EV's action box. Rows are keyed per user type with
``session = i * K + k`` and an ``ev`` column, so the summary, the intervals and the policy − MPC
differences per user type pool the EVs of that type. :func:`ev_shares` gives each EV's share and
:func:`fleet_spread` the best / median / worst EV per controller.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from fedcharge.config import Config
from fedcharge.evaluation.controllers import PolicyController, make_reference_controller
from fedcharge.evaluation.evaluate import (EvaluationResult, evaluation_env, run_controller, share_of_savings,
                                           summarize)
from fedcharge.fleet import ev_config, ev_user_type, fleet
from fedcharge.run import RunDir
from fedcharge.run.agents import RunResources
from fedcharge.users import SessionSampler

#: the seed stream of EV i's evaluation sessions: [evaluation.seed, EV_STREAM + i]
EV_STREAM = 10_000


def ev_sessions(cfg: Config, prices, index: int, count: int, ecfg: Config | None = None) -> list:
    """EV ``index``'s evaluation sessions, drawn from its own habits on evaluation days (seeded);
    ``ecfg``: its :func:`~fedcharge.fleet.ev_config`, where already built."""
    ecfg = ecfg if ecfg is not None else ev_config(cfg, index)
    utype = next(t for t in ecfg.users.types if t.name == ev_user_type(cfg, index))  # the EV's own habits
    sampler = SessionSampler(utype, ecfg.users, prices, split="eval", history_h=ecfg.prices.history_h)
    return sampler.sample_many(count, np.random.default_rng([cfg.evaluation.seed, EV_STREAM + index]))


def fleet_evaluation(cfg: Config, prices, run_dir: Path | None, names: Sequence[str]) -> EvaluationResult:
    """Every controller of ``names`` on every EV's own sessions (see the module docstring)."""
    names = list(dict.fromkeys(["uncontrolled", "optimal", *names]))
    K = cfg.evaluation.sessions_per_client
    run = RunDir(run_dir) if run_dir is not None else None
    global_w = None
    local = cfg.federation.mode == "local"
    if "policy" in names:
        if run is None or not run.has_policy():
            raise FileNotFoundError(f"controller 'policy' needs a trained run (checkpoints/ in {run_dir})")
        global_w = None if local else run.load_weights("global")
    resources = RunResources(cfg, prices)
    frames, seconds = [], dict.fromkeys(names, 0.0)
    for ev in fleet(cfg):
        ecfg = ev_config(cfg, ev.index)
        sessions = {ev.user_type: ev_sessions(cfg, prices, ev.index, K, ecfg)}
        env = evaluation_env(ecfg, prices)
        for name in names:
            if name == "policy":
                assert run is not None
                agent = resources.new_agent(seed=0, index=ev.index, env=env)  # the EV's action box and battery
                weights = run.load_weights(ev.index) if local or global_w is None else global_w
                agent.set_weights(weights)
                ctrl = PolicyController(agent)
            else:
                ctrl = make_reference_controller(name, ecfg, prices)
            t0 = time.perf_counter()
            df = run_controller(ctrl, sessions, env)
            seconds[name] += time.perf_counter() - t0
            frames.append(df.assign(session=df["session"] + ev.index * K, ev=ev.index))
    per_session = pd.concat(frames, ignore_index=True)
    result = EvaluationResult(summarize(per_session), per_session, seconds)
    result.fleet = ev_shares(per_session)
    n = per_session["ev"].nunique()
    result.notes.append(f"fleet: {n} EVs x {K} sessions of their own (evaluation.sessions_per_client)")
    return result


def ev_shares(per_session: pd.DataFrame) -> pd.DataFrame:
    """Each EV's share of optimal savings per controller: columns ev, user_type, controller, sessions,
    reward, share_of_optimal_savings (NaN where the EV's optimum does not beat uncontrolled)."""
    means = per_session.groupby(["ev", "user_type", "controller"], sort=True)["reward"].agg(["mean", "size"])
    rows = []
    for (ev, ut), block in means.groupby(level=[0, 1]):
        by = block.droplevel([0, 1])
        unc, opt = by.loc["uncontrolled", "mean"], by.loc["optimal", "mean"]
        for ctrl, row in by.iterrows():
            rows.append({"ev": int(ev), "user_type": ut, "controller": ctrl, "sessions": int(row["size"]),
                         "reward": float(row["mean"]), "share_of_optimal_savings": share_of_savings(row["mean"], unc, opt)})
    return pd.DataFrame(rows)


def fleet_spread(shares: pd.DataFrame) -> dict[str, dict[str, float]]:
    """{controller: {best, median, worst, evs}}: the spread of the EVs' shares (EVs without a share left out)."""
    out: dict[str, dict[str, float]] = {}
    for ctrl, block in shares.groupby("controller", sort=False):
        s = block["share_of_optimal_savings"].dropna().to_numpy()
        if s.size:
            out[str(ctrl)] = {"best": float(s.max()), "median": float(np.median(s)), "worst": float(s.min()),
                              "evs": int(s.size)}
    return out
