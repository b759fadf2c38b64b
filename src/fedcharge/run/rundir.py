"""The layout of a run directory and atomic reads/writes of its files.

A run directory ``DIR`` (``fedcharge train --out DIR``; ``evaluate``, ``simulate-week`` and
``report`` add to it)::

    DIR/config.yaml                          resolved config of the run
    DIR/run.json                             mode, agents, rounds completed, wall time, failures
    DIR/metrics.csv                          one row per agent per round (training episodes)
    DIR/eval_metrics.csv                     deterministic evaluation on evaluation days, every K rounds
    DIR/rounds.csv                           per-round wall time / client training time / failures
    DIR/checkpoints/global_round_XXXX.npz    global (averaged) weights after round XXXX (0000: initial)
    DIR/checkpoints/global_latest.npz
    DIR/checkpoints/agent_<i>_latest.npz     agent i's own upload of its last completed round
    DIR/checkpoints/policy.json              the networks' dimensions (SACAgent.dims) of every .npz
    DIR/state/agent_<i>_rXXXX.pt             agent i's full state (buffer, optimisers, ...) for --resume
    DIR/tb/                                  TensorBoard events
    DIR/eval_sessions.json                   the fixed evaluation sessions (fedcharge.evaluation.sessions)
    DIR/evaluation.csv, evaluation.json      summary of `fedcharge evaluate`
    DIR/evaluation_sessions.csv              its per-session results
    DIR/week/                                `fedcharge simulate-week` (trace.csv, costs.csv, PNGs)
    DIR/training.png, report.html            `fedcharge plot training`, `fedcharge report`
    DIR/superlink.log, flwr-run.log          logs of ``--runtime superlink``

Every ``.npz`` is ``np.savez`` of the flat weights dict (keys ``actor.*``, ``critic1.*``,
``critic2.*``) that :meth:`fedcharge.learner.SACAgent.set_weights` takes. In ``local`` mode
nothing is ever averaged into the agents; ``global_*`` there is only the (unused) mean of the
uploads — load ``which=<agent index>`` instead.

Every write goes to a temporary file in the same directory and is then ``os.replace``-d onto
its name: a reader (the progress bar, a concurrent ``evaluate``) or a crash mid-write never
sees a half-written file; the old file stays until the new one is complete.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
import shutil
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fedcharge.config import Config, load_config

if TYPE_CHECKING:  # torch-backed; imported where used
    from fedcharge.learner.sac import SACAgent


def atomic_write(path: str | os.PathLike[str], write: Callable[[Path], Any]) -> Path:
    """Call ``write(tmp)`` on a temporary path next to ``path`` (same suffix), then replace ``path``.

    If ``write`` raises, the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Atomically write ``text`` (UTF-8, line endings as given) to ``path``."""
    return atomic_write(path, lambda tmp: tmp.write_bytes(text.encode("utf-8")))


def write_json(path: str | os.PathLike[str], data: Any, indent: int | None = 2) -> Path:
    """Atomically write ``data`` as JSON."""
    return write_text(path, json.dumps(data, indent=indent))


def save_weights(path: str | os.PathLike[str], weights: dict[str, np.ndarray]) -> Path:
    """Atomically ``np.savez`` a flat weights dict."""
    return atomic_write(path, lambda tmp: np.savez(tmp, **weights))  # type: ignore[arg-type]  # numpy's stub


def _csv_text(rows: Iterable[Sequence[Any]]) -> str:
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    return buf.getvalue()


_STATE_RE = re.compile(r"^agent_(\d+)_r(\d+)\.pt$")


@dataclass(frozen=True)
class AgentStates:
    """A folder of agents' full states, ``agent_<i>_rXXXX.pt`` (:meth:`SACAgent.save`), one per round.

    ``DIR/state`` of a run, or a node-local folder (``--node-config 'state-dir=...'``).
    """

    path: Path

    def file(self, agent: int, server_round: int) -> Path:
        """Path of agent ``agent``'s state after round ``server_round``."""
        return Path(self.path) / f"agent_{agent}_r{server_round:04d}.pt"

    def _rounds(self, agent: int) -> list[tuple[int, Path]]:
        d = Path(self.path)
        if not d.is_dir():
            return []
        return sorted((int(m.group(2)), p) for p in d.iterdir()
                      if (m := _STATE_RE.match(p.name)) and int(m.group(1)) == agent)

    def latest(self, agent: int, before_round: int) -> tuple[Path, int] | None:
        """(path, round) of the newest state of ``agent`` saved after a round < ``before_round``."""
        older = [(r, p) for r, p in self._rounds(agent) if r < before_round]
        return (older[-1][1], older[-1][0]) if older else None

    def save(self, agent_obj: "SACAgent", agent: int, server_round: int, keep: int = 2) -> Path:
        """Atomically write the agent's full state for ``server_round``; keep the newest ``keep`` files."""
        path = atomic_write(self.file(agent, server_round), agent_obj.save)
        for r, p in self._rounds(agent)[:-keep]:
            if r < server_round:
                p.unlink(missing_ok=True)
        return path


@dataclass(frozen=True)
class RunDir:
    """One run directory (see the module docstring): the path of each of its files, and their I/O."""

    path: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))

    # ------------------------------------------------------------------ layout
    config = property(lambda self: self.path / "config.yaml", doc="resolved config of the run")
    info = property(lambda self: self.path / "run.json", doc="run status, failures, last evaluation")
    metrics = property(lambda self: self.path / "metrics.csv", doc="training metrics per agent per round")
    eval_metrics = property(lambda self: self.path / "eval_metrics.csv", doc="server-side evaluations")
    rounds = property(lambda self: self.path / "rounds.csv", doc="per-round timing and client counts")
    checkpoints = property(lambda self: self.path / "checkpoints", doc="weights (.npz) and policy.json")
    policy_dims = property(lambda self: self.checkpoints / "policy.json", doc="network dimensions")
    state = property(lambda self: AgentStates(self.path / "state"), doc="agents' full states (resume)")
    tb = property(lambda self: self.path / "tb", doc="TensorBoard events")
    eval_sessions = property(lambda self: self.path / "eval_sessions.json", doc="fixed evaluation sessions")
    evaluation_csv = property(lambda self: self.path / "evaluation.csv", doc="evaluation summary")
    evaluation_json = property(lambda self: self.path / "evaluation.json", doc="evaluation summary (JSON)")
    evaluation_sessions = property(lambda self: self.path / "evaluation_sessions.csv", doc="per session")
    week = property(lambda self: self.path / "week", doc="one-week simulation")
    training_png = property(lambda self: self.path / "training.png", doc="training curves (Fig. 5)")
    report = property(lambda self: self.path / "report.html", doc="the HTML report")
    superlink_log = property(lambda self: self.path / "superlink.log", doc="log of the private SuperLink")
    flwr_log = property(lambda self: self.path / "flwr-run.log", doc="log of `flwr run`")

    # ------------------------------------------------------------------ run.json, config.yaml
    def read_info(self) -> dict[str, Any]:
        """run.json as a dict (``{}`` where there is none)."""
        if not self.info.is_file():
            return {}
        return dict(json.loads(self.info.read_text()))

    def write_info(self, info: dict[str, Any]) -> None:
        """Atomically (re)write run.json."""
        write_json(self.info, info)

    def write_config(self, cfg: Config) -> None:
        """Atomically write the resolved config as config.yaml."""
        write_text(self.config, cfg.to_yaml())

    def read_config(self) -> Config:
        """The run's config.yaml (``FileNotFoundError`` where there is none)."""
        if not self.config.is_file():
            raise FileNotFoundError(f"no {self.config}: not a fedcharge training run directory")
        return load_config(self.config)

    # ------------------------------------------------------------------ CSV tables
    def start_csv(self, path: Path, columns: Sequence[str], keep_rounds: int | None = None) -> None:
        """Write ``path`` with just its header, or (``keep_rounds``) keep its rows of rounds <= it.

        A resumed run keeps the rows of the rounds it had completed and re-does the others.
        """
        rows: list[list[str]] = []
        if keep_rounds is not None and path.is_file():
            with path.open(newline="") as f:
                old = list(csv.reader(f))
            if old:
                columns, rows = old[0], [r for r in old[1:] if r and int(r[0]) <= keep_rounds]
        write_text(path, _csv_text([list(columns), *rows]))

    def append_csv(self, path: Path, rows: Iterable[Sequence[Any]]) -> None:
        """Atomically rewrite ``path`` with ``rows`` appended."""
        old = path.read_bytes().decode("utf-8") if path.is_file() else ""
        write_text(path, old + _csv_text(rows))

    def read_csv(self, path: Path) -> list[dict[str, str]]:
        """The rows of a CSV table as dicts (``[]`` where the file does not exist)."""
        if not path.is_file():
            return []
        with path.open(newline="") as f:
            return list(csv.DictReader(f))

    def clear_training(self) -> None:
        """Remove what an earlier training run left (tables, run.json, agent states) before a new one."""
        for p in (self.rounds, self.metrics, self.eval_metrics, self.info):
            p.unlink(missing_ok=True)
        shutil.rmtree(self.state.path, ignore_errors=True)

    # ------------------------------------------------------------------ checkpoints
    def weights_path(self, which: str | int = "global", round: int | None = None) -> Path:
        """Path of a checkpoint: ``which="global"`` (latest, or ``round``) or an agent index."""
        d = self.checkpoints
        if isinstance(which, (int, np.integer)) or (isinstance(which, str) and which.isdigit()):
            if round is not None:
                raise ValueError("per-agent checkpoints exist only for the latest round")
            return d / f"agent_{int(which)}_latest.npz"
        if which != "global":
            raise ValueError(f"which must be 'global' or an agent index, got {which!r}")
        return d / ("global_latest.npz" if round is None else f"global_round_{int(round):04d}.npz")

    def load_weights(self, which: str | int = "global", round: int | None = None) -> dict[str, np.ndarray]:
        """Flat weights dict: the global model (``"global"``, latest or ``round``) or agent ``i``'s upload."""
        path = self.weights_path(which, round)
        if not path.is_file():
            raise FileNotFoundError(f"no checkpoint {path} (is {self.path} a fedcharge training run?)")
        with np.load(path) as z:
            return {k: z[k].copy() for k in z.files}

    def save_global(self, server_round: int, weights: dict[str, np.ndarray], dims: dict[str, Any]) -> None:
        """The global model after ``server_round`` (0: initial), as that round's and the latest
        checkpoint, with the networks' dimensions (:meth:`SACAgent.dims`) in policy.json."""
        write_json(self.policy_dims, dims)
        save_weights(self.weights_path("global", server_round), weights)
        save_weights(self.weights_path("global"), weights)

    def save_agent(self, agent: int, weights: dict[str, np.ndarray]) -> None:
        """Agent ``agent``'s own upload of its last completed round."""
        save_weights(self.weights_path(agent), weights)

    def has_policy(self) -> bool:
        """Whether the run holds a trained policy (a ``*_latest.npz`` checkpoint)."""
        return self.checkpoints.is_dir() and any(self.checkpoints.glob("*_latest.npz"))

    def load_policy(self, which: str | int = "global", round: int | None = None) -> "SACAgent":
        """A :class:`~fedcharge.learner.SACAgent` with a checkpoint's weights (actor + critics).

        Built from checkpoints/policy.json alone (no environment, no price data); targets,
        alpha and buffer are fresh — what acting with ``agent.act(obs, deterministic=True)`` needs.
        """
        from fedcharge.learner.sac import SACAgent  # torch: keeps the CLI's start-up fast

        if not self.policy_dims.is_file():
            raise FileNotFoundError(f"no {self.policy_dims} (the networks' dimensions): train the run again "
                                    "with this version of fedcharge")
        weights = self.load_weights(which, round)
        agent = SACAgent.from_dims(json.loads(self.policy_dims.read_text()))
        agent.set_weights(weights)
        return agent
