"""Evaluating a run directory (``fedcharge evaluate``): its prices, its trained policy, the controllers
by name, the learning curve of its global model, and the evaluation files it writes.

Playing: :mod:`fedcharge.evaluation.play`; scoring: :mod:`fedcharge.evaluation.scoring`; the table the
command prints: :mod:`fedcharge.evaluation.tables`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from fedcharge.config import Config
from fedcharge.evaluation.controllers import (
    REFERENCE_CONTROLLERS,
    HybridController,
    PolicyController,
    make_reference_controller,
)
from fedcharge.evaluation.play import evaluation_env, play_controllers, play_fleet, run_controller
from fedcharge.evaluation.scoring import EvaluationResult, summarize
from fedcharge.evaluation.sessions import evaluation_sessions, run_user_types
from fedcharge.rundir import RunDir, RunDirBusyError, atomic_write, file_digest, write_json
from fedcharge.session import Session


def load_run_prices(cfg: Config):
    """The run's price data (``fedcharge.prices.load_prices``)."""
    from fedcharge.prices import load_prices  # provided by the prices package

    return load_prices(cfg.prices)


def has_trained_policy(run_dir: Path) -> bool:
    """Whether ``run_dir`` holds a trained policy (checkpoints of ``fedcharge train``)."""
    return RunDir(run_dir).has_policy()


def load_run_policy(run_dir: Path, cfg: Config, name: str = "policy", round: int | None = None) -> PolicyController:
    """The trained controller of a run: the global model (federated, centralized), or each
    agent's own model for its user type (local-only runs, or where no global model exists).

    The global model is the one of the round run.json names as the last completed (``round``: that
    round's instead); where that checkpoint is missing this refuses (``FileNotFoundError`` naming it and
    the rounds saved) rather than score another round. The networks are built from the run's
    checkpoints alone (:meth:`RunDir.load_policy`)."""
    run = RunDir(run_dir)
    info = run.read_info()
    mode = info.get("mode", cfg.federation.mode)
    agents = info.get("agents", cfg.federation.agents)
    agents = [a if isinstance(a, str) else a.get("user_type", a.get("name")) for a in agents]
    if mode != "local" and (run.global_rounds() or run.weights_path("global").is_file()):
        final = run.final_round(round)
        return PolicyController(run.load_policy("global", round=final), name=name)
    if round is not None:
        raise ValueError(f"--round {round}: {run_dir} is a {mode!r} run without global checkpoints (each agent "
                         "keeps only its last upload)")
    per_type: dict[str, Any] = {}
    for i, ut in enumerate(agents):
        if ut not in per_type and run.weights_path(i).is_file():
            per_type[ut] = run.load_policy(i)
    if not per_type:
        raise FileNotFoundError(f"{run_dir}: no checkpoints (checkpoints/global_latest.npz or agent_<i>_latest.npz)")
    return PolicyController(per_type, name=name)


def has_trained_hybrid(run_dir: Path) -> bool:
    """Whether ``run_dir``'s networks include the hybrid's correction (trained with ``hybrid.enabled``); an
    unreadable checkpoints/policy.json is a :class:`~fedcharge.rundir.CorruptFileError`."""
    run = RunDir(run_dir)
    if not (run.has_policy() and run.policy_dims.is_file()):
        return False
    dims = run.policy_dimensions()  # a corrupt file: its CorruptFileError, not "not trained with it"
    return isinstance(dims, dict) and bool(dims.get("soc_value"))


def load_run_hybrid(run_dir: Path | None, cfg: Config, prices: Any, round: int | None = None) -> HybridController:
    """The ``hybrid`` controller of a trained run: the MPC (the forecast of ``make_reference_controller("mpc")``)
    with the correction network of the run's policy (:func:`load_run_policy`: the global model, or each type's
    own)."""
    if run_dir is None or not has_trained_hybrid(run_dir):
        raise FileNotFoundError(f"controller 'hybrid' needs a run trained with hybrid.enabled: true (checkpoints/ in "
                                f"{run_dir} with the hybrid's network)")
    policy = load_run_policy(run_dir, cfg, round=round)
    values = ({t: policy.policy_for(t).soc_value for t in run_user_types(cfg)} if policy.per_type
              else policy.policy_for("").soc_value)
    mpc = make_reference_controller("mpc", cfg, prices)
    return HybridController(cfg, mpc.forecaster, values, prices.train_mean_usd_per_mwh, prices.train_std_usd_per_mwh)


def refuse_while_training(run_dir: Path) -> None:
    """Refuse (:class:`~fedcharge.rundir.RunDirBusyError`) to evaluate a run directory that a live
    ``fedcharge train`` holds: its checkpoints and records are not final yet."""
    lock = RunDir(run_dir).lock()
    if lock.owner_alive():
        own = lock.owner() or {}
        raise RunDirBusyError(f"{run_dir} is being trained right now (pid {own.get('pid', '?')}, started "
                              f"{own.get('started', '?')}): its policy is not final; evaluate it when training "
                              "ends, or give --round R to score the global model of a round it has completed")


def build_controllers(names: Sequence[str], cfg: Config, prices: Any, run_dir: Path | None,
                      round: int | None = None) -> list[Any]:
    """The controllers named ``names`` (``policy``: the run's trained policy, see :func:`load_run_policy`;
    ``round``: the global model of that round)."""
    out: list[Any] = []
    for n in names:
        if n == "policy":
            if run_dir is None or not has_trained_policy(run_dir):
                raise FileNotFoundError(
                    f"controller 'policy' needs a trained run (checkpoints/ in {run_dir}); "
                    f"train with `fedcharge train --out DIR` or pick from {', '.join(REFERENCE_CONTROLLERS)}"
                )
            out.append(load_run_policy(run_dir, cfg, round=round))
        elif n == "hybrid":
            out.append(load_run_hybrid(run_dir, cfg, prices, round=round))
        else:
            out.append(make_reference_controller(n, cfg, prices))
    return out


def default_controllers(run_dir: Path | None) -> list[str]:
    """The reference controllers, plus ``policy`` where ``run_dir`` holds checkpoints (and ``hybrid`` where they
    include the hybrid's network)."""
    names = list(REFERENCE_CONTROLLERS)
    if run_dir is not None and has_trained_policy(run_dir):
        names.append("policy")
        if has_trained_hybrid(run_dir):
            names.append("hybrid")
    return names


def evaluate_run(
    run_dir: Path,
    cfg: Config,
    controllers: Sequence[str] | None = None,
    prices=None,
    write: bool = True,
    curve: bool = True,
    round: int | None = None,
) -> EvaluationResult:
    """Evaluate ``controllers`` (default: the reference ones, plus ``policy`` if the run has
    checkpoints) on the run's evaluation sessions; write evaluation.csv/.json (and the
    per-session CSV) into ``run_dir``. With ``policy`` and ``curve``, also the global model's
    learning curve on the same sessions (:func:`learning_curve`, at :func:`curve_rounds`):
    ``result.curve``, DIR/learning_curve.csv. The policy is the global model of the round run.json names as
    the last completed (``round``: that round's, the curve up to it); a run that is being trained is
    refused unless ``round`` names one it has completed."""

    run_dir = Path(run_dir)
    if round is None:
        refuse_while_training(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if prices is None:
        prices = load_run_prices(cfg)
    names = list(controllers) if controllers else default_controllers(run_dir)
    source = RunDir(run_dir).policy_source(round)  # before loading: what this evaluation is of
    if cfg.fleet.varies:  # no two EVs alike: each on its own sessions and battery
        if "hybrid" in names:
            raise ValueError("controller 'hybrid' is not evaluated EV by EV in a fleet whose EVs differ "
                             "(fleet.* variation); evaluate policy and mpc there")
        weights = fleet_policy_weights(run_dir, cfg, round) if "policy" in names else None
        result = play_fleet(cfg, prices, names, weights)
        if write:
            write_result(result, run_dir, source)
        return result
    sessions = evaluation_sessions(cfg, prices, run_dir)
    ctrls = build_controllers(names, cfg, prices, run_dir, round)
    result = play_controllers(cfg, prices, sessions, ctrls)
    rounds = curve_rounds(run_dir, cfg) if "policy" in names and curve else []
    rounds = [r for r in rounds if round is None or r <= round]
    if rounds:
        result.curve = learning_curve(cfg, prices, sessions, result, run_dir, rounds)
    if write:
        write_result(result, run_dir, source)
    return result


def curve_rounds(run_dir: Path, cfg: Config) -> list[int]:
    """The rounds the learning curve scores: every ``federation.eval_every``-th (10 where it is 0) and
    the last, where the run kept that round's global checkpoint; none for a ``local`` run (its agents
    are never averaged: there is no global model to follow)."""
    run = RunDir(run_dir)
    info = run.read_info() if run.info.is_file() else {}
    if info.get("mode", cfg.federation.mode) == "local":
        return []
    saved = run.global_rounds()
    if not saved:
        return []
    every = cfg.federation.eval_every or 10
    last = saved[-1]
    return [r for r in saved if r > 0 and (r % every == 0 or r == last)]


def learning_curve(cfg: Config, prices, sessions: Mapping[str, Sequence[Session]], result: "EvaluationResult",
                   run_dir: Path, rounds: Sequence[int]) -> pd.DataFrame:
    """The global model's share of optimal savings after each of ``rounds``, per user type and pooled
    (``all``), on the evaluation's own sessions against its ``uncontrolled`` and ``optimal`` rewards.

    Columns: round, user_type, sessions, reward, share_of_optimal_savings (one row per round and type)."""
    run = RunDir(run_dir)
    env = evaluation_env(cfg, prices)
    refs = result.per_session[result.per_session.controller.isin(["uncontrolled", "optimal"])]
    frames = []
    for r in rounds:
        policy = PolicyController(run.load_policy("global", round=r), name="policy")
        per = pd.concat([refs, run_controller(policy, sessions, env)], ignore_index=True)
        s = summarize(per)
        s = s[s.controller == "policy"][["user_type", "sessions", "reward", "share_of_optimal_savings"]]
        frames.append(s.assign(round=int(r)))
    cols = ["round", "user_type", "sessions", "reward", "share_of_optimal_savings"]
    return pd.concat(frames, ignore_index=True)[cols] if frames else pd.DataFrame(columns=cols)


def evaluation_problem(run_dir: Path) -> str | None:
    """Why DIR's evaluation files cannot be shown as the evaluation of the run's current checkpoints
    (``None``: they can): evaluation.json missing or unreadable, one of the files it lists missing or not
    matching its recorded digest (damaged, cut short or edited), or computed from other checkpoints
    (``policy_source``)."""
    run = RunDir(run_dir)
    if not run.evaluation_json.is_file():
        return f"{run.evaluation_json} is missing: what the evaluation files are of is unknown"
    try:
        data = json.loads(run.evaluation_json.read_text(encoding="utf-8"))
        recorded, source = dict(data.get("files") or {}), data.get("policy_source")
    except (ValueError, UnicodeDecodeError, AttributeError, TypeError) as exc:
        return f"{run.evaluation_json}: not a valid evaluation record ({exc})"
    for name, digest in recorded.items():
        path = run.path / name
        if not path.is_file():
            return f"{path} is missing (evaluation.json lists it)"
        if file_digest([path]) != digest:
            return f"{path} does not match the digest evaluation.json records for it (damaged, cut short or edited)"
    if not run.is_current(source if isinstance(source, dict) else None):
        return "the evaluation was computed from older checkpoints than the run holds now"
    return None


def evaluation_is_current(run_dir: Path) -> bool:
    """Whether DIR's evaluation files are intact and of the run's current checkpoints (:func:`evaluation_problem`)."""
    return evaluation_problem(run_dir) is None


def write_result(result: EvaluationResult, run_dir: Path, source: dict[str, Any] | None = None) -> list[Path]:
    """Atomically write evaluation.csv, evaluation_sessions.csv (fleet_evaluation.csv, learning_curve.csv
    where the result has them) and, last, evaluation.json: the result, ``source`` (the checkpoints it
    evaluated, :meth:`RunDir.policy_source`) and the digest of each file written before it."""
    run = RunDir(run_dir)
    source = run.policy_source() if source is None else source
    written = [
        atomic_write(run.evaluation_csv, lambda p: result.summary.to_csv(p, index=False, float_format="%.6g")),
        atomic_write(run.evaluation_sessions,
                     lambda p: result.per_session.to_csv(p, index=False, float_format="%.8g")),
    ]
    if result.fleet is not None:
        fleet = result.fleet
        written.append(atomic_write(run.fleet_evaluation, lambda p: fleet.to_csv(p, index=False, float_format="%.6g")))
    else:
        run.fleet_evaluation.unlink(missing_ok=True)
    curve = result.curve
    if curve is not None:  # learning_curve.csv belongs to this evaluation, an older one goes
        written.append(atomic_write(run.learning_curve, lambda p: curve.to_csv(p, index=False, float_format="%.6g")))
    else:
        run.learning_curve.unlink(missing_ok=True)
    files = {p.name: file_digest([p]) for p in written}
    data = result.to_json() | {"policy_source": source, "files": files}
    return [*written, write_json(run.evaluation_json, data)]


def fleet_policy_weights(run_dir: Path, cfg: Config, round: int | None = None) -> Any:
    """EV i's policy weights in a fleet's run: the global model of the last completed round (``round``:
    that round's; ``local`` runs: the EV's own upload)."""
    run = RunDir(run_dir)
    if not run.has_policy():
        raise FileNotFoundError(f"controller 'policy' needs a trained run (checkpoints/ in {run_dir})")
    if cfg.federation.mode == "local":
        if round is not None:
            raise ValueError(f"--round {round}: a 'local' run keeps only each EV's last upload")
        return lambda i: run.load_weights(i)
    global_w = run.load_weights("global", run.final_round(round))
    return lambda i: global_w
