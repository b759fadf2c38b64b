"""The fixed evaluation sessions of a run: seeded, per user type, on evaluation days.

``evaluation_sessions(cfg, prices, run_dir)`` draws ``cfg.evaluation.sessions_per_type``
sessions of every user type of the run's agents (:func:`run_user_types`) from the *eval*
split (seed ``cfg.evaluation.seed``; user type i of ``cfg.users.types`` draws from
``default_rng([seed, i])``) and saves them
to ``run_dir/eval_sessions.json`` (:meth:`Session.to_dict`, prices included). When the
file exists it is read back instead, so every controller, in every later evaluation,
plays exactly the same sessions and prices. A file that does not match the config
(user types, count, history length) is an error, never silently redrawn.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from fedcharge.config import Config
from fedcharge.fleet import ev_config, ev_user_type
from fedcharge.prices.data import PriceData
from fedcharge.rundir import RunDir, write_json
from fedcharge.session import Session
from fedcharge.users import SessionSampler, Split

SESSIONS_FILE = RunDir(Path(".")).eval_sessions.name
FORMAT_VERSION = 1


class EvaluationSessionsError(ValueError):
    """The saved evaluation sessions do not fit the run's config."""


def run_user_types(cfg: Config) -> list[str]:
    """The user types a run is evaluated on: those of its agents (``federation.agents``,
    each once, in order) — in the paper's set-up the three types of ``cfg.users``."""
    return list(dict.fromkeys(cfg.federation.agents))


def draw_sessions(
    cfg: Config, prices: PriceData, split: Split, per_type: int, seed: int, stream: int = 0
) -> dict[str, list[Session]]:
    """Fresh seeded draw on ``split`` days: user type name -> ``per_type`` sessions, for every
    type of :func:`run_user_types`.

    User type ``name`` draws from ``default_rng([seed, stream + i])`` with ``i`` its index in
    ``cfg.users.types`` (so a type's sessions do not depend on which others are drawn);
    ``stream`` keeps other draws from the same seed apart.
    """
    out: dict[str, list[Session]] = {}
    index = {t.name: i for i, t in enumerate(cfg.users.types)}
    for name in run_user_types(cfg):
        i = index[name]
        ut = cfg.users.types[i]
        sampler = SessionSampler(ut, cfg.users, prices, split=split, history_h=cfg.prices.history_h)
        out[ut.name] = sampler.sample_many(per_type, np.random.default_rng([seed, stream + i]))
    return out


def draw_evaluation_sessions(cfg: Config, prices) -> dict[str, list[Session]]:
    """Fresh draw of the evaluation sessions: :func:`draw_sessions` on the eval split,
    ``cfg.evaluation.sessions_per_type`` per type, seed ``cfg.evaluation.seed``, stream 0."""
    ev = cfg.evaluation
    return draw_sessions(cfg, prices, "eval", ev.sessions_per_type, ev.seed)


def save_sessions(path: Path, sessions: dict[str, list[Session]], cfg: Config) -> Path:
    """Atomically save ``sessions`` (with the config's seed, count and history length) as JSON."""
    data = {
        "format": FORMAT_VERSION,
        "seed": cfg.evaluation.seed,
        "sessions_per_type": cfg.evaluation.sessions_per_type,
        "history_h": cfg.prices.history_h,
        "sessions": {name: [s.to_dict() for s in ss] for name, ss in sessions.items()},
    }
    return write_json(path, data, indent=None)


def load_sessions(path: Path) -> tuple[dict[str, list[Session]], dict]:
    """(sessions by user type, metadata) from a saved file."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise EvaluationSessionsError(f"{path}: cannot read evaluation sessions: {exc}") from None
    if data.get("format") != FORMAT_VERSION:
        raise EvaluationSessionsError(f"{path}: unknown format {data.get('format')!r}")
    sessions = {name: [Session.from_dict(d) for d in ds] for name, ds in data["sessions"].items()}
    meta = {k: v for k, v in data.items() if k != "sessions"}
    return sessions, meta


def evaluation_sessions(cfg: Config, prices, run_dir: Path | None = None) -> dict[str, list[Session]]:
    """The run's evaluation sessions: read from ``run_dir/eval_sessions.json`` or drawn and saved there."""
    path = RunDir(run_dir).eval_sessions if run_dir is not None else None
    if path is not None and path.is_file():
        sessions, meta = load_sessions(path)
        want = run_user_types(cfg)
        problems = []
        if sorted(sessions) != sorted(want):
            problems.append(f"user types {sorted(sessions)} != config {sorted(want)}")
        if meta.get("seed") != cfg.evaluation.seed:
            problems.append(f"evaluation.seed {meta.get('seed')} != config {cfg.evaluation.seed}")
        if meta.get("history_h") != cfg.prices.history_h:
            problems.append(f"history_h {meta.get('history_h')} != config {cfg.prices.history_h}")
        counts = {len(v) for v in sessions.values()}
        if counts != {cfg.evaluation.sessions_per_type}:
            problems.append(f"sessions per type {sorted(counts)} != config {cfg.evaluation.sessions_per_type}")
        if problems:
            raise EvaluationSessionsError(
                f"{path} does not match the config ({'; '.join(problems)}); delete it to draw new sessions"
            )
        return {name: sessions[name] for name in want}
    sessions = draw_evaluation_sessions(cfg, prices)
    if path is not None:
        save_sessions(path, sessions, cfg)
    return sessions


#: the seed stream of EV i's evaluation sessions: [evaluation.seed, EV_STREAM + i]
EV_STREAM = 10_000


def ev_sessions(cfg: Config, prices, index: int, count: int, ecfg: Config | None = None) -> list:
    """EV ``index``'s evaluation sessions, drawn from its own habits on evaluation days (seeded);
    ``ecfg``: its :func:`~fedcharge.fleet.ev_config`, where already built."""
    ecfg = ecfg if ecfg is not None else ev_config(cfg, index)
    utype = next(t for t in ecfg.users.types if t.name == ev_user_type(cfg, index))  # the EV's own habits
    sampler = SessionSampler(utype, ecfg.users, prices, split="eval", history_h=ecfg.prices.history_h)
    return sampler.sample_many(count, np.random.default_rng([cfg.evaluation.seed, EV_STREAM + index]))
