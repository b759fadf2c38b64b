"""Checkpoints a training run leaves, and how to load them back.

Layout of a run directory ``DIR`` (written by :mod:`fedcharge.federation.server_app`)::

    DIR/config.yaml                          resolved config of the run
    DIR/run.json                             mode, agents, rounds completed, wall time, failures
    DIR/metrics.csv                          one row per agent per round (training episodes)
    DIR/eval_metrics.csv                     deterministic evaluation on evaluation days, every K rounds
    DIR/rounds.csv                           per-round wall time / client training time / failures
    DIR/checkpoints/global_round_XXXX.npz    global (averaged) weights after round XXXX (0000: initial)
    DIR/checkpoints/global_latest.npz
    DIR/checkpoints/agent_<i>_latest.npz     agent i's own upload of its last completed round
    DIR/state/agent_<i>_rXXXX.pt             agent i's full state (buffer, optimisers, ...) for --resume
    DIR/tb/                                  TensorBoard events

Every ``.npz`` is ``np.savez`` of the flat weights dict (keys ``actor.*``, ``critic1.*``,
``critic2.*``) that :meth:`fedcharge.learner.SACAgent.set_weights` takes.

In ``local`` mode nothing is ever averaged into the agents; ``global_*`` there is only the
(unused) mean of the uploads — evaluate ``which=<agent index>`` instead.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

CHECKPOINTS = "checkpoints"


def save_weights(path: str | os.PathLike[str], weights: dict[str, np.ndarray]) -> Path:
    """Atomically ``np.savez`` a flat weights dict."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **weights)
    os.replace(tmp, path)
    return path


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k].copy() for k in z.files}


def weights_path(run_dir: str | os.PathLike[str], which: str | int = "global", round: int | None = None) -> Path:
    """Path of a checkpoint: ``which="global"`` (latest, or ``round``) or an agent index."""
    d = Path(run_dir) / CHECKPOINTS
    if isinstance(which, (int, np.integer)) or (isinstance(which, str) and which.isdigit()):
        if round is not None:
            raise ValueError("per-agent checkpoints exist only for the latest round")
        return d / f"agent_{int(which)}_latest.npz"
    if which != "global":
        raise ValueError(f"which must be 'global' or an agent index, got {which!r}")
    return d / ("global_latest.npz" if round is None else f"global_round_{int(round):04d}.npz")


def load_weights(run_dir: str | os.PathLike[str], which: str | int = "global", round: int | None = None) -> dict[str, np.ndarray]:
    """Flat weights dict of a run: the global model (``"global"``) or agent ``i``'s own upload.

    ``round``: a given round's global model (``global_round_XXXX.npz``) instead of the latest.
    """
    path = weights_path(run_dir, which, round)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint {path} (is {run_dir} a fedcharge training run?)")
    return _read_npz(path)


def load_run_config(run_dir: str | os.PathLike[str]):
    from fedcharge.config import load_config

    path = Path(run_dir) / "config.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"no {path}: not a fedcharge training run directory")
    return load_config(path)


def load_policy(run_dir: str | os.PathLike[str], which: str | int = "global", round: int | None = None):
    """A :class:`~fedcharge.learner.SACAgent` with the run's weights (actor + critics) loaded.

    The agent is built from the run's ``config.yaml``; only the exchanged weights are loaded
    (targets, alpha, buffer are fresh) — what acting with ``agent.act(obs, deterministic=True)``
    needs.
    """
    from fedcharge.federation.task import agent_user_type, new_agent

    cfg = load_run_config(run_dir)
    weights = load_weights(run_dir, which, round)
    user_type = None
    if which != "global":
        user_type = agent_user_type(cfg, int(which))
    agent = new_agent(cfg, seed=cfg.federation.seed, user_type=user_type)
    agent.set_weights(weights)
    return agent


def read_run_info(run_dir: str | os.PathLike[str]) -> dict[str, Any]:
    path = Path(run_dir) / "run.json"
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:  # being replaced right now: try once more
        return json.loads(path.read_text())
