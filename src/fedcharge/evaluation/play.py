"""Playing controllers on sessions (docs/model.md §8): every controller plays every session through
:class:`EVChargingEnv` (the environment computes reward, projection and bills; nothing is
re-implemented here), one row of metrics per session; a fleet's EVs each on sessions of their own,
with their own battery. Scoring the rows: :mod:`fedcharge.evaluation.scoring`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from fedcharge import metrics as M
from fedcharge.agent_setup import RunResources
from fedcharge.config import Config
from fedcharge.env.ev_env import EVChargingEnv
from fedcharge.env.factory import state_price_inputs
from fedcharge.evaluation.controllers import PolicyController, StepContext, make_reference_controller
from fedcharge.evaluation.scoring import METRICS, EvaluationResult, ev_shares, summarize
from fedcharge.evaluation.sessions import ev_sessions
from fedcharge.fleet import ev_config, fleet
from fedcharge.session import Session


class _NoSampler:
    """The evaluation env only plays given sessions."""

    prices = None

    def sample(self, rng):  # pragma: no cover - guard
        raise RuntimeError("the evaluation environment plays given sessions only")


def evaluation_env(cfg: Config, prices) -> EVChargingEnv:
    """A single EVChargingEnv with the training-set observation scaling of ``prices``."""

    return EVChargingEnv(cfg, _NoSampler(), **state_price_inputs(cfg, prices))


def play_session(controller, env: EVChargingEnv, session: Session, trace: bool = False) -> dict[str, Any]:
    """Play one session; returns its metrics (and with ``trace`` the hourly steps)."""
    obs, _ = env.reset(options={"session": session})
    controller.begin(session)
    soc = float(session.soc_arrival)
    out: dict[str, Any] = dict.fromkeys(METRICS, 0.0)
    steps = []
    for k in range(session.duration_h):
        a = controller.act(obs, StepContext(session, k, soc))
        obs, r, terminated, _, info = env.step(np.array([a], dtype=np.float64))
        out[M.REWARD.key] += r
        for part in M.REWARD_PARTS:
            out[part.key] += info[part.key]
        out["cost_usd"] += info["cost_usd"]
        e = info["energy_kwh"]
        if e > 0:
            out["energy_charged_kwh"] += e
        else:
            out["energy_discharged_kwh"] -= e
        if trace:
            steps.append(
                {
                    "k": k,
                    "hour": info["hour"],
                    "soc": soc,
                    "soc_end": info["soc"],
                    "action": info["action_applied"],
                    "price_usd_per_mwh": info["price_usd_per_mwh"],
                    "energy_kwh": e,
                    "cost_usd": info["cost_usd"],
                    "reward": r,
                }
            )
        soc = float(info["soc"])
    out["soc_final"] = soc
    out["unmet_soc"] = max(float(session.soc_departure) - soc, 0.0)
    if trace:
        out["trace"] = steps
    return out


def run_controller(controller, sessions: Mapping[str, Sequence[Session]], env: EVChargingEnv) -> pd.DataFrame:
    """One row per session: controller, user_type, session (index), duration_h, METRICS."""
    rows = []
    for user_type, ss in sessions.items():
        for i, s in enumerate(ss):
            m = play_session(controller, env, s)
            rows.append({"controller": controller.name, "user_type": user_type, "session": i,
                         "duration_h": s.duration_h, **m})
    return pd.DataFrame(rows)



def play_controllers(
    cfg: Config,
    prices,
    sessions: Mapping[str, Sequence[Session]],
    controllers: Sequence[Any],
) -> EvaluationResult:
    """Play every controller on every session; ``uncontrolled`` and ``optimal`` are added if missing."""
    env = evaluation_env(cfg, prices)
    ctrls = list(controllers)
    names = [c.name for c in ctrls]
    if len(set(names)) != len(names):
        raise ValueError(f"controller names must be unique, got {names}")
    for needed in ("optimal", "uncontrolled"):
        if needed not in names:
            ctrls.insert(0, make_reference_controller(needed, cfg, prices))
    order = {n: i for i, n in enumerate(["uncontrolled", "threshold", "mpc", "optimal"])}
    ctrls.sort(key=lambda c: order.get(c.name, 10))
    frames, seconds = [], {}
    for c in ctrls:
        t0 = time.perf_counter()
        frames.append(run_controller(c, sessions, env))
        seconds[c.name] = time.perf_counter() - t0
    per_session = pd.concat(frames, ignore_index=True)
    result = EvaluationResult(summarize(per_session), per_session, seconds)
    # sanity: the perfect-foresight optimum bounds every controller on every session
    key = ["user_type", "session"]
    opt = per_session[per_session.controller == "optimal"].set_index(key)["reward"]
    for c in ctrls:
        if c.name == "optimal":
            continue
        r = per_session[per_session.controller == c.name].set_index(key)["reward"]
        worst = float((r - opt).max())
        if worst > 1e-6:  # pragma: no cover - would be a bug in the LP or the environment
            result.notes.append(f"WARNING: {c.name} beats the optimum by {worst:.3g} on some session")
    n = sum(len(v) for v in sessions.values())
    for c in ctrls:
        if getattr(c, "solves", 0):
            result.notes.append(
                f"{c.name}: {c.solves} LP solves, {1e3 * c.solve_time_s / c.solves:.3f} ms per solve (HiGHS)"
            )
    result.notes.append(f"{n} sessions ({', '.join(f'{k}: {len(v)}' for k, v in sessions.items())})")
    return result



def ev_batteries(cfg: Config) -> pd.DataFrame:
    """Each EV's battery as it is simulated: columns ev, capacity_kwh, charger_kw, a_max (fraction of capacity
    an hour at full power)."""
    rows = []
    for ev in fleet(cfg):
        b = ev_config(cfg, ev.index).battery
        rows.append({"ev": ev.index, "capacity_kwh": float(b.capacity_kwh),
                     "charger_kw": float(b.a_max * b.capacity_kwh), "a_max": float(b.a_max)})
    return pd.DataFrame(rows)


def play_fleet(cfg: Config, prices: Any, names: Sequence[str],
               policy_weights: Callable[[int], dict[str, np.ndarray]] | None = None) -> EvaluationResult:
    """Every controller of ``names`` on every EV's own sessions.

    In a fleet with personal variation (``fleet.*``, :mod:`fedcharge.fleet`) no two EVs share a model,
    so each EV is played alone: EV i plays ``evaluation.sessions_per_client`` sessions drawn on
    evaluation days from its own habits (:func:`~fedcharge.evaluation.sessions.ev_sessions`), every
    controller built from the EV's own config (its battery in the env, the LP and the MPC), ``policy``
    an agent with the EV's action box holding ``policy_weights(i)``. Rows are keyed per user type with
    ``session = i * K + k`` and an ``ev`` column, so the summary, the intervals and the policy − MPC
    differences per user type pool the EVs of that type; ``result.fleet`` is each EV's share
    (:func:`~fedcharge.evaluation.scoring.ev_shares`)."""
    names = list(dict.fromkeys(["uncontrolled", "optimal", *names]))
    if "policy" in names and policy_weights is None:
        raise ValueError("controller 'policy' needs the policy's weights")
    K = cfg.evaluation.sessions_per_client
    resources = RunResources(cfg, prices)
    frames, seconds = [], dict.fromkeys(names, 0.0)
    for ev in fleet(cfg):
        ecfg = ev_config(cfg, ev.index)
        sessions = {ev.user_type: ev_sessions(cfg, prices, ev.index, K, ecfg)}
        env = evaluation_env(ecfg, prices)
        for name in names:
            if name == "policy":
                assert policy_weights is not None
                agent = resources.new_agent(seed=0, index=ev.index, env=env)  # the EV's action box and battery
                agent.set_weights(policy_weights(ev.index))
                ctrl: Any = PolicyController(agent)
            else:
                ctrl = make_reference_controller(name, ecfg, prices)
            t0 = time.perf_counter()
            df = run_controller(ctrl, sessions, env)
            seconds[name] += time.perf_counter() - t0
            frames.append(df.assign(session=df["session"] + ev.index * K, ev=ev.index))
    per_session = pd.concat(frames, ignore_index=True)
    result = EvaluationResult(summarize(per_session), per_session, seconds)
    result.fleet = ev_shares(per_session, ev_batteries(cfg))
    n = per_session["ev"].nunique()
    result.notes.append(f"fleet: {n} EVs x {K} sessions of their own (evaluation.sessions_per_client)")
    return result
