"""The global model a run starts from (``federation.initial_model``, or its own pretraining, ``pretrain``):
another run's, e.g. a policy pretrained on simulated users, checked against this run's networks before
anything starts.

A run directory gives the global model of its last completed round (the round its run.json names: a
round cut short is never taken); a ``.npz`` file is taken as it is (a run's
``checkpoints/global_round_XXXX.npz``). What does not fit is one line: which file, and which
weight is missing, extra or of another shape.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

from fedcharge.config import Config, ConfigError
from fedcharge.rundir.files import CorruptFileError, check_zip
from fedcharge.rundir.layout import RunDir

#: the train config's key of :func:`start_temperature` (the ServerApp sends it, a fresh agent starts with it)
INITIAL_ALPHA = "initial-alpha"


def start_model(cfg: Config, run_dir: str | os.PathLike[str]) -> Path | None:
    """What round 1 of ``cfg``'s run in ``run_dir`` starts from: ``federation.initial_model``, the pretraining run
    (RUN_DIR/pretrain) where the run pretrains, or None (fresh networks)."""
    if cfg.federation.initial_model is not None:
        return Path(cfg.federation.initial_model)
    if cfg.pretrain.rounds > 0:
        pre = RunDir(Path(run_dir)).pretrain
        if not RunDir(pre).info.is_file():  # a deployment run (flwr run) whose pretraining was not trained first
            raise ConfigError(f"{pre}: this run starts from its pretraining (pretrain.rounds = {cfg.pretrain.rounds}),"
                              " which is not there: train it first with `fedcharge train --config CONFIG --out "
                              f"{Path(run_dir)} --pretrain-only` (simulated EVs, on this machine)")
        return pre
    return None


def initial_model_file(path: str | os.PathLike[str]) -> Path:
    """The checkpoint ``federation.initial_model`` names: a run directory's last completed global model,
    or the file itself. :class:`ConfigError` where there is none."""
    p = Path(path)
    if p.is_dir():
        try:
            run = RunDir(p)
            return run.weights_path("global", run.final_round())
        except (FileNotFoundError, ValueError) as exc:
            raise ConfigError(f"federation.initial_model {p}: no completed global model to start from "
                              f"({exc})") from None
    if not p.is_file():
        raise ConfigError(f"federation.initial_model {p}: no such run directory or checkpoint file")
    return p


def load_initial_model(path: str | os.PathLike[str], shapes: dict[str, tuple[int, ...]]) -> dict[str, np.ndarray]:
    """The weights of ``federation.initial_model``, float32, checked against ``shapes`` (the run's networks,
    :meth:`SACAgent.weight_shapes`): the same keys, each of the same shape, every value finite."""
    file = initial_model_file(path)
    try:
        check_zip(file)
        with np.load(file) as z:
            weights = {k: np.asarray(z[k], dtype=np.float32) for k in z.files}
    except (CorruptFileError, ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise ConfigError(f"federation.initial_model {file}: not a readable checkpoint ({exc})") from None
    missing = [k for k in shapes if k not in weights]
    extra = [k for k in weights if k not in shapes]
    wrong = [f"{k} {tuple(weights[k].shape)} (this run's {tuple(s)})" for k, s in shapes.items()
             if k in weights and tuple(weights[k].shape) != tuple(s)]
    problems = ([f"missing {', '.join(missing[:3])}"] if missing else []) + \
               ([f"not in this run's networks: {', '.join(extra[:3])}"] if extra else []) + \
               ([f"of another shape: {', '.join(wrong[:3])}"] if wrong else [])
    if problems:
        raise ConfigError(f"federation.initial_model {file}: its networks do not fit this run's ({'; '.join(problems)}"
                          "): it was trained with other state features (observation.*, prices.history_h) or "
                          "widths (sac.actor_hidden, sac.critic_hidden)")
    bad = [k for k, w in weights.items() if not np.all(np.isfinite(w))]
    if bad:
        raise ConfigError(f"federation.initial_model {file}: weights that are not finite in {', '.join(bad[:3])}")
    return {k: weights[k] for k in shapes}


def start_temperature(path: str | os.PathLike[str]) -> float | None:
    """The SAC temperature an agent of a run that starts from ``path``'s model starts with: the mean over its
    agents of alpha in the last completed round of that run (its metrics.csv), so that an EV fine-tuning a
    pretrained policy does not start at ``sac.initial_alpha`` (1), whose entropy bonus would pull the pretrained
    actor towards random actions before its temperature has come down. None: ``path`` is a checkpoint file,
    or its run recorded no alpha (keep ``sac.initial_alpha``)."""
    p = Path(path)
    if not p.is_dir():
        return None
    run = RunDir(p)
    try:
        last = run.final_round()
        rows = run.read_csv(run.metrics)
    except (FileNotFoundError, ValueError, OSError):
        return None
    alphas = [float(r["alpha"]) for r in rows if r.get("status") == "ok" and r.get("alpha") not in (None, "")
              and int(r["round"]) == last]
    alphas = [a for a in alphas if np.isfinite(a) and a > 0]
    return float(np.mean(alphas)) if alphas else None
