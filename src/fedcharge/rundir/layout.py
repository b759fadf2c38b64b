"""The layout of a run directory: the path of each of its files, and their reads and writes.

A run directory ``DIR`` (``fedcharge train --out DIR``; ``evaluate``, ``simulate-week`` and
``report`` add to it)::

    DIR/config.yaml                          resolved config of the run
    DIR/run.json                             mode, agents, rounds completed, wall time, status, failures
    DIR/run.lock                             pid and start time of the run that owns DIR (RunLock)
    DIR/metrics.csv                          one row per agent per round (training episodes)
    DIR/eval_metrics.csv                     deterministic evaluation on evaluation days, every K rounds
    DIR/rounds.csv                           per-round wall time / client training time / failures
    DIR/checkpoints/global_round_XXXX.npz    global (averaged) weights after round XXXX (0000: initial)
    DIR/checkpoints/global_latest.npz
    DIR/checkpoints/agent_<i>_latest.npz     agent i's own upload of its last completed round
    DIR/checkpoints/policy.json              the networks' dimensions (SACAgent.dims) of every .npz
    DIR/state/agent_<i>_rXXXX.npz            agent i's full state (buffer, optimisers, ...) for --resume
    DIR/tb/                                  TensorBoard events
    DIR/eval_sessions.json                   the fixed evaluation sessions (fedcharge.evaluation.sessions)
    DIR/evaluation.csv, evaluation.json      summary of `fedcharge evaluate`
    DIR/evaluation_sessions.csv              its per-session results
    DIR/learning_curve.csv                   its share of optimal savings of the global model by round
    DIR/fleet_evaluation.csv                 a fleet's: each EV's share per controller
    DIR/week/                                `fedcharge simulate-week` (trace.csv, costs.csv, PNGs, source.json)
    DIR/training.png, report.html            `fedcharge plot training`, `fedcharge report`
    DIR/superlink.log, flwr-run.log          logs of ``--runtime superlink``

Every ``.npz`` is ``np.savez`` of the flat weights dict (keys ``actor.*``, ``critic1.*``,
``critic2.*``) that :meth:`fedcharge.learner.SACAgent.set_weights` takes. In ``local`` mode
nothing is ever averaged into the agents; ``global_*`` there is only the (unused) mean of the
uploads — load ``which=<agent index>`` instead.

Every write goes to a temporary file in the same directory, is flushed to disk (``fsync``) and is
then ``os.replace``-d onto its name: a reader (the progress bar, a concurrent ``evaluate``), a
crash or a power cut mid-write never sees a half-written file; the old file stays until the new
one is complete, and a failed write (a full disk) leaves no temporary file behind. The server
flushes the directory entries of a round's files once per round (:func:`sync_dirs_at_end`); agent
states (``DIR/state``) are flushed every 10th round only (:class:`AgentStates`).

A run directory is owned by one training run at a time: ``DIR/run.lock`` (:class:`RunLock`) holds
the owner's pid and start time; a lock left by a dead process is taken over with a warning.
A checkpoint or state file that does not read back (truncated, bit-flipped) raises
:class:`CorruptFileError`; ``--resume`` falls back to the newest intact one.
"""


from __future__ import annotations

import csv
import json
import logging
import re
import shutil
import zipfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fedcharge.config import Config, config_from_dict, settings_digest
from fedcharge.rundir.files import (
    CorruptFileError,
    atomic_write,
    check_zip,
    csv_text,
    file_digest,
    is_intact,
    link_or_copy,
    save_weights,
    write_json,
    write_text,
)
from fedcharge.rundir.lock import RunLock

if TYPE_CHECKING:  # jax-backed; imported where used
    from fedcharge.learner.sac import SACAgent


_STATE_RE = re.compile(r"^agent_(\d+)_r(\d+)\.npz$")
#: agent states of fedcharge 0.1 (its PyTorch learner's torch.save files), which this learner cannot continue
_LEGACY_STATE_RE = re.compile(r"^agent_(\d+)_r(\d+)\.pt$")


class LegacyStatesError(ValueError):
    """A folder of agent states holds fedcharge 0.1's PyTorch states (``agent_<i>_rXXXX.pt``)."""


@dataclass(frozen=True)
class AgentStates:
    """A folder of agents' full states, ``agent_<i>_rXXXX.npz`` (:meth:`SACAgent.save`), one per round.

    ``DIR/state`` of a run, or a node-local folder (``--node-config 'state-dir=...'``).

    Every state file is written atomically (a complete file or none, also when the process is
    killed), but flushed to disk (``fsync``) only every ``sync_every``-th round (a flush of a 2 MB
    state costs ~10-25 ms, about what the round's training does); the newest flushed one is kept
    until a newer one is flushed. After a power cut, ``--resume`` falls back to the newest round
    whose files read back intact: at most ``sync_every - 1`` rounds are trained again.
    """

    path: Path
    sync_every: int = 10

    def file(self, agent: int, server_round: int) -> Path:
        """Path of agent ``agent``'s state after round ``server_round``."""
        return Path(self.path) / f"agent_{agent}_r{server_round:04d}.npz"

    def check_not_legacy(self) -> None:
        """Raise :class:`LegacyStatesError` where the folder holds fedcharge 0.1's PyTorch agent states
        (``agent_<i>_rXXXX.pt``), which this learner (JAX) cannot continue: never a silent fresh start."""
        d = Path(self.path)
        old = sorted(p.name for p in d.iterdir() if _LEGACY_STATE_RE.match(p.name)) if d.is_dir() else []
        if old:
            raise LegacyStatesError(
                f"{d} holds agent states of fedcharge 0.1's PyTorch learner ({old[-1]}, {len(old)} file(s)); "
                "this fedcharge learns with JAX and cannot continue them: train the run again (--overwrite or "
                "another --out), or finish it with fedcharge 0.1")

    def _rounds(self, agent: int) -> list[tuple[int, Path]]:
        d = Path(self.path)
        if not d.is_dir():
            return []
        return sorted((int(m.group(2)), p) for p in d.iterdir()
                      if (m := _STATE_RE.match(p.name)) and int(m.group(1)) == agent)

    def saved(self, agent: int, before_round: int) -> list[Path]:
        """Every state file of ``agent`` saved after a round < ``before_round``, oldest first."""
        return [p for r, p in self._rounds(agent) if r < before_round]

    def latest(self, agent: int, before_round: int) -> tuple[Path, int] | None:
        """(path, round) of the newest intact state of ``agent`` saved after a round < ``before_round``
        (a truncated or corrupt file is skipped with a warning: the next older one is used)."""
        older = [(r, p) for r, p in self._rounds(agent) if r < before_round]
        for r, p in reversed(older):
            if is_intact(p):
                return p, r
            logging.getLogger(__name__).warning("agent %d: state %s is corrupt or truncated; trying an older one",
                                                agent, p)
        return None

    def save(self, agent_obj: "SACAgent", agent: int, server_round: int, keep: int = 3) -> Path:
        """Atomically write the agent's full state for ``server_round``; keep the newest ``keep`` files
        and the newest one flushed to disk (every :attr:`sync_every`-th round is, see the class).

        Three: the server records a round while the agents train the next
        (:mod:`fedcharge.rundir.background`), so a run stopped during round r + 1 may have marked only
        round r - 1 completed, and ``--resume`` continues from the agents' states of round r - 1."""
        path = atomic_write(self.file(agent, server_round), agent_obj.save, sync=server_round % self.sync_every == 0)
        rounds = self._rounds(agent)
        synced = max((r for r, _ in rounds if r % self.sync_every == 0 and r <= server_round), default=None)
        for r, p in rounds[:-keep]:
            if r < server_round and r != synced:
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
    fleet_evaluation = property(lambda self: self.path / "fleet_evaluation.csv",
                                doc="each EV's share of optimal savings per controller (a fleet's evaluation)")
    learning_curve = property(lambda self: self.path / "learning_curve.csv",
                              doc="the global model's share of optimal savings by round (`fedcharge evaluate`)")
    week = property(lambda self: self.path / "week", doc="one-week simulation")
    training_png = property(lambda self: self.path / "training.png", doc="training curves (Fig. 5)")
    report = property(lambda self: self.path / "report.html", doc="the HTML report")
    superlink_log = property(lambda self: self.path / "superlink.log", doc="log of the private SuperLink")
    flwr_log = property(lambda self: self.path / "flwr-run.log", doc="log of `flwr run`")
    lock_file = property(lambda self: self.path / "run.lock", doc="the owner of the directory (RunLock)")
    pretrain = property(lambda self: self.path / "pretrain",
                        doc="the run's pretraining (pretrain.rounds > 0): a run directory of its own")
    week_source = property(lambda self: self.week / "source.json", doc="which checkpoints week/ was made from")

    def lock(self, warn: Callable[[str], None] | None = None) -> RunLock:
        """The directory's :class:`RunLock` (not yet acquired)."""
        return RunLock(self.lock_file, warn)

    def run_files(self) -> list[Path]:
        """Every file and folder of a run this class names (what ``--overwrite`` removes)."""
        return [self.config, self.info, self.metrics, self.eval_metrics, self.rounds, self.checkpoints,
                self.state.path, self.tb, self.eval_sessions, self.evaluation_csv, self.evaluation_json,
                self.evaluation_sessions, self.learning_curve, self.fleet_evaluation, self.week, self.training_png,
                self.report, self.superlink_log, self.flwr_log, self.pretrain]

    def holds_run(self) -> bool:
        """Whether the directory holds (part of) a training run: run.json, config.yaml, its tables,
        checkpoints, states or TensorBoard events (a folder with only an evaluation of the reference
        controllers does not)."""
        return any(p.exists() for p in (self.info, self.config, self.metrics, self.eval_metrics, self.rounds,
                                        self.checkpoints, self.state.path, self.tb))

    def clear_run(self) -> None:
        """Remove every file and folder of an earlier run (``train --overwrite``)."""
        for p in self.run_files():
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink(missing_ok=True)
        for tmp in self.path.glob(".*.tmp*"):
            tmp.unlink(missing_ok=True)

    # ------------------------------------------------------------------ run.json, config.yaml
    def read_info(self) -> dict[str, Any]:
        """run.json as a dict (``{}`` where there is none; :class:`CorruptFileError` where it does not parse)."""
        if not self.info.is_file():
            return {}
        try:
            return dict(json.loads(self.info.read_text(encoding="utf-8")))
        except (ValueError, UnicodeDecodeError, TypeError) as exc:
            raise CorruptFileError(self.info, f"not a valid run.json ({exc})") from None

    def trained_config(self) -> Config | None:
        """The config run.json records the run was trained with (``None``: no run.json, or one of an older
        fedcharge that records none); :class:`CorruptFileError` where run.json does not parse or its config
        does not match its ``config_sha256`` (edited by hand)."""
        info = self.read_info()
        recorded = info.get("config")
        if not isinstance(recorded, dict):
            return None
        # the record as written (a later fedcharge may add settings with defaults: the run stays readable)
        if info.get("config_sha256") not in (None, settings_digest(recorded)):
            raise CorruptFileError(self.info, "its config does not match its config_sha256 (edited by hand?)")
        return config_from_dict(recorded, str(self.info))

    def write_info(self, info: dict[str, Any]) -> None:
        """Atomically (re)write run.json."""
        write_json(self.info, info)

    def write_config(self, cfg: Config) -> None:
        """Atomically write the resolved config as config.yaml."""
        write_text(self.config, cfg.to_yaml())

    # ------------------------------------------------------------------ CSV tables
    def start_csv(self, path: Path, columns: Sequence[str], keep_rounds: int | None = None) -> None:
        """Write ``path`` with just its header, or (``keep_rounds``) keep its rows of rounds <= it.

        A resumed run keeps the rows of the rounds it had completed and re-does the others (a damaged
        table is refused, :meth:`read_csv`, not cut to what still parses).
        """
        rows: list[list[str]] = []
        if keep_rounds is not None and path.is_file():
            old = self._csv_rows(path, ("round",))
            if old:
                columns = old[0]
                rows = [r for n, r in old[1:] if self._round_of(path, n, r) <= keep_rounds]
        write_text(path, csv_text([list(columns), *rows]))

    def append_csv(self, path: Path, rows: Iterable[Sequence[Any]]) -> None:
        """Atomically rewrite ``path`` with ``rows`` appended."""
        old = path.read_bytes().decode("utf-8") if path.is_file() else ""
        write_text(path, old + csv_text(rows))

    def read_csv(self, path: Path, columns: Sequence[str] = ()) -> list[dict[str, str]]:
        """The rows of a CSV table as dicts (``[]`` where the file does not exist or is empty).

        :class:`CorruptFileError`, naming the file and the line, where it is not UTF-8 text, where its
        header lacks one of ``columns``, or where a row has another number of fields than the header (a
        file cut short or damaged): never the rows that still parse, silently."""
        rows = self._csv_rows(path, columns)
        return [dict(zip(rows[0], r)) for _, r in rows[1:]] if rows else []

    @staticmethod
    def _csv_rows(path: Path, columns: Sequence[str] = ()) -> list[Any]:
        """[header, (line, row), ...] of ``path`` ([]: no file or an empty one), checked as :meth:`read_csv` says."""
        if not path.is_file():
            return []
        try:
            text = path.read_bytes().decode("utf-8")
        except UnicodeDecodeError as exc:
            raise CorruptFileError(path, f"not UTF-8 text (byte {exc.start}): damaged?") from None
        try:
            parsed = list(csv.reader(text.splitlines()))
        except csv.Error as exc:
            raise CorruptFileError(path, f"not a CSV table ({exc})") from None
        if not parsed:
            return []
        header = parsed[0]
        missing = [c for c in columns if c not in header]
        if missing:
            raise CorruptFileError(path, f"its header lacks the column(s) {', '.join(missing)}: damaged?")
        out: list[Any] = [header]
        for n, row in enumerate(parsed[1:], start=2):
            if row and len(row) != len(header):
                raise CorruptFileError(path, f"line {n} has {len(row)} of the header's {len(header)} fields "
                                             "(cut short or damaged)")
            if row:
                out.append((n, row))
        return out

    @staticmethod
    def _round_of(path: Path, line: int, row: Sequence[str]) -> int:
        try:
            return int(row[0])
        except ValueError:
            raise CorruptFileError(path, f"line {line}: round {row[0]!r} is not a number (damaged?)") from None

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
        check_zip(path)
        try:
            with np.load(path) as z:
                return {k: z[k].copy() for k in z.files}
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
            raise CorruptFileError(path, f"not a readable checkpoint ({exc})") from None

    def policy_files(self) -> list[Path]:
        """The checkpoints a trained policy is loaded from (``*_latest.npz``)."""
        return sorted(self.checkpoints.glob("*_latest.npz")) if self.checkpoints.is_dir() else []

    def policy_source(self, round: int | None = None) -> dict[str, Any]:
        """What a policy evaluation is computed from: the run's rounds completed and a digest of its
        checkpoints (``round``: of that round's global checkpoint, recorded as ``round``; ``{}`` where the
        directory holds no policy)."""
        files = self.policy_files()
        if not files:
            return {}
        done = {"rounds_completed": int(self.read_info().get("rounds_completed", 0))}
        if round is not None:
            path = self.weights_path("global", round)
            return done | {"round": int(round), "checkpoints_sha256": file_digest([path] if path.is_file() else [])}
        return done | {"checkpoints_sha256": file_digest(files)}

    def is_current(self, recorded: dict[str, Any] | None) -> bool:
        """Whether ``recorded`` (the ``policy_source`` stored with an evaluation) matches the run now."""
        now = self.policy_source()
        if not now:
            return True  # reference controllers only: nothing to go stale
        if not recorded:
            return False
        return bool(recorded.get("checkpoints_sha256") == now["checkpoints_sha256"])

    def recorded_source(self, path: Path, key: str | None = None) -> dict[str, Any] | None:
        """The ``policy_source`` recorded in JSON file ``path`` (under ``key``), ``None`` where absent."""
        if not path.is_file():
            return None
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            raise CorruptFileError(path, f"not valid JSON ({exc})") from None
        if key is not None:
            data = data.get(key) if isinstance(data, dict) else None
        return data if isinstance(data, dict) else None

    def save_global(self, server_round: int, weights: dict[str, np.ndarray], dims: dict[str, Any]) -> None:
        """The global model after ``server_round`` (0: initial), as that round's and the latest
        checkpoint, with the networks' dimensions (:meth:`SACAgent.dims`) in policy.json (written
        where it differs: the same every round of a run)."""
        text = json.dumps(dims, indent=2)
        try:
            same = self.policy_dims.read_text(encoding="utf-8") == text
        except (OSError, UnicodeDecodeError):
            same = False
        if not same:
            write_text(self.policy_dims, text)
        written = save_weights(self.weights_path("global", server_round), weights)
        link_or_copy(written, self.weights_path("global"))

    def save_agent(self, agent: int, weights: dict[str, np.ndarray]) -> None:
        """Agent ``agent``'s own upload of its last completed round."""
        save_weights(self.weights_path(agent), weights)

    def has_policy(self) -> bool:
        """Whether the run holds a trained policy (a ``*_latest.npz`` checkpoint)."""
        return self.checkpoints.is_dir() and any(self.checkpoints.glob("*_latest.npz"))

    def final_round(self, round: int | None = None) -> int:
        """The round whose global model is the run's policy: ``round`` where given, else the last completed
        round run.json names. Refuses (``FileNotFoundError`` naming the file and the rounds on disk) where
        run.json is missing or names no round (a newer checkpoint may be of a round cut short) and where that
        round's global checkpoint is missing (an older round is never scored instead);
        :class:`CorruptFileError` where run.json does not parse."""
        saved = round_span(self.global_rounds()) or "none"
        explicit = round is not None
        if round is None:
            done = self.read_info().get("rounds_completed")
            if not isinstance(done, int) or isinstance(done, bool):
                what = "is missing" if not self.info.is_file() else "names no completed round (rounds_completed)"
                raise FileNotFoundError(f"{self.info} {what}: which round's global model is the run's policy is "
                                        f"unknown (global checkpoints on disk: rounds {saved}); restore it, or name "
                                        "a round (evaluate --round R)")
            round = done
        path = self.weights_path("global", round)
        if not path.is_file():
            what = (f"round {round} has no global checkpoint" if explicit else
                    f"run.json says {round} rounds completed, and that round's global model, the run's policy, is "
                    "missing")
            raise FileNotFoundError(f"{path}: {what} (rounds saved: {saved}); give --round R to score one of those")
        return round

    def global_rounds(self) -> list[int]:
        """The rounds whose global checkpoint (``global_round_XXXX.npz``) is on disk, ascending (0: initial)."""
        return sorted(int(p.stem.rsplit("_", 1)[1]) for p in self.checkpoints.glob("global_round_[0-9]*.npz")
                      if p.stem.rsplit("_", 1)[1].isdigit())

    def policy_dimensions(self) -> Any:
        """checkpoints/policy.json, the networks' dimensions (:meth:`SACAgent.dims`), as read; a missing file is a
        FileNotFoundError, an unreadable one a :class:`CorruptFileError`."""
        if not self.policy_dims.is_file():
            raise FileNotFoundError(f"no {self.policy_dims} (the networks' dimensions): train the run again "
                                    "with this version of fedcharge")
        try:
            return json.loads(self.policy_dims.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            raise CorruptFileError(self.policy_dims, f"not valid JSON ({exc})") from None
        except OSError as exc:
            raise CorruptFileError(self.policy_dims, f"unreadable ({exc.strerror or exc})") from None

    def load_policy(self, which: str | int = "global", round: int | None = None) -> "SACAgent":
        """A :class:`~fedcharge.learner.SACAgent` with a checkpoint's weights (actor + critics).

        Built from checkpoints/policy.json alone (no environment, no price data); targets,
        alpha and buffer are fresh — what acting with ``agent.act(obs, deterministic=True)`` needs.
        """
        # jax: keeps the CLI's start-up fast
        from fedcharge.learner.runtime import configure
        from fedcharge.learner.sac import SACAgent

        dims = self.policy_dimensions()
        weights = self.load_weights(which, round)
        sac = dims.get("sac") if isinstance(dims, dict) else None
        if isinstance(sac, dict):  # the process's XLA threads and compilation cache, as training's
            configure(sac.get("num_threads", 1), str(sac.get("compile_cache", "user")), self.path)
        agent = SACAgent.from_dims(dims)
        agent.set_weights(weights)
        return agent


def round_span(rounds: Sequence[int]) -> str:
    """Rounds as ``1-3, 5``."""
    rs, out = sorted(set(rounds)), []
    i = 0
    while i < len(rs):
        j = i
        while j + 1 < len(rs) and rs[j + 1] == rs[j] + 1:
            j += 1
        out.append(str(rs[i]) if i == j else f"{rs[i]}-{rs[j]}")
        i = j + 1
    return ", ".join(out)
