"""Bad inputs and faults, tried on the real ``fedcharge`` command line: how does each one end?

Every case runs ``python -m fedcharge.cli ...`` as a subprocess in a fresh temporary folder (with a
timeout) and its outcome is classified automatically:

    ok         the input was accepted and handled correctly (e.g. a missing --out folder created)
    clear      refused: exit code != 0, no Python traceback, and the output names the problem
    traceback  a Python traceback was printed
    silent     exit code 0 where the command should have refused, or a refusal whose message does not
               name the problem (no traceback, but the expected words are missing)
    lost       data of an earlier run is gone or changed where it should have been kept
    hang       the timeout expired (or, for a signal, the process or its children did not go away)
    error      the benchmark could not set the case up (not a verdict on fedcharge)

A small run directory is trained once at the start (2 rounds, tiny networks) and copied for every
case that needs one. The script always exits 0: it measures, it does not gate.

    python benchmarks/bad_inputs.py [--only SUBSTR] [--keep DIR] [--json OUT]
"""

from __future__ import annotations

import argparse
import copy
import csv
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

try:
    import psutil
except ImportError:  # the signal cases fall back to `ps`
    psutil = None

REPO = Path(__file__).resolve().parents[1]
CAISO_NAME = "CAISO_LoadSettlementPriceReport_2017_Jan01-Jun19.xlsx"
TRACEBACK = "Traceback (most recent call last)"
OUTCOMES = ("ok", "clear", "traceback", "silent", "lost", "hang", "error")
PASSING = ("ok", "clear")

# a run small enough to train in seconds on two cores
TINY: dict[str, Any] = {
    "prices": {"model_days": 45},
    "sac": {"batch_size": 16, "learning_starts": 16, "buffer_size": 2000,
            "actor_hidden": [32, 32], "critic_hidden": [32, 32]},
    "federation": {"num_rounds": 2, "eval_every": 0, "eval_sessions": 2, "agents": ["standard", "early"]},
    "evaluation": {"sessions_per_type": 3, "smpc_scenarios": 2},
}


def find_caiso() -> Path | None:
    env = os.environ.get("FEDCHARGE_CAISO_XLSX")
    for p in ([Path(env)] if env else []) + [REPO.parent / "shared/data" / CAISO_NAME,
                                             REPO.parent.parent / "shared/data" / CAISO_NAME]:
        if p.is_file():
            return p
    return None


def gpu_maybe() -> bool:
    """Whether this machine may have an NVIDIA GPU (cheap: no torch import)."""
    return shutil.which("nvidia-smi") is not None or Path("/dev/nvidiactl").exists()


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


# --------------------------------------------------------------------------- running the CLI
@dataclass
class Result:
    rc: int | None  # None: timed out
    out: str  # stdout + stderr
    wall_s: float

    @property
    def timed_out(self) -> bool:
        return self.rc is None

    @property
    def text(self) -> str:
        """The output with rich's line wrapping undone (for matching words)."""
        return re.sub(r"\s+", " ", self.out)


def cli_env(cache: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.update(FLWR_TELEMETRY_ENABLED="0", FLWR_DISABLE_UPDATE_CHECK="1", COLUMNS="250", NO_COLOR="1",
               TERM="dumb", FEDCHARGE_CACHE=str(cache), PYTHONUNBUFFERED="1")
    return env


def kill_group(pgid: int) -> None:
    """SIGKILL what is left of a process group this script started."""
    try:
        os.killpg(pgid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def run_cli(args: list[str], cwd: Path, env: dict[str, str], timeout: float) -> Result:
    t0 = time.time()
    with tempfile.TemporaryFile() as buf:
        p = subprocess.Popen([sys.executable, "-m", "fedcharge.cli", *map(str, args)], cwd=cwd, env=env,
                             stdout=buf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             start_new_session=True)
        try:
            rc: int | None = p.wait(timeout)
        except subprocess.TimeoutExpired:
            rc = None
        kill_group(p.pid)  # stray Ray workers of a finished or timed-out command
        if rc is None:
            p.wait()
        buf.seek(0)
        out = buf.read().decode("utf-8", errors="replace")
    return Result(rc, out, time.time() - t0)


# --------------------------------------------------------------------------- one case
@dataclass
class Ctx:
    """What a case sees: its own folder, the shared tiny run, helpers to write files."""

    dir: Path
    base_run: Path | None
    caiso: Path | None
    env: dict[str, str]
    notes: list[str] = field(default_factory=list)
    saved: dict[str, Any] = field(default_factory=dict)

    def write(self, name: str, data: str | bytes) -> Path:
        p = self.dir / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data.encode() if isinstance(data, str) else data)
        return p

    def config(self, over: dict[str, Any] | None = None, name: str = "cfg.yaml", base: bool = True) -> Path:
        data = deep_merge(TINY, over or {}) if base else (over or {})
        return self.write(name, yaml.safe_dump(data, sort_keys=False))

    def tiny_yaml(self, extra: str = "", name: str = "cfg.yaml") -> Path:
        """The tiny config as text with ``extra`` appended (for raw-YAML faults)."""
        return self.write(name, yaml.safe_dump(TINY, sort_keys=False) + extra)

    def run_copy(self, name: str = "run") -> Path:
        if self.base_run is None:
            raise RuntimeError("the shared tiny run could not be trained")
        dst = self.dir / name
        shutil.copytree(self.base_run, dst)
        return dst

    def cli(self, args: list[str], timeout: float = 120) -> Result:
        return run_cli(args, self.dir, self.env, timeout)


Check = Callable[[Ctx, Result], "tuple[str, str] | None"]


@dataclass
class Case:
    """One bad input: set-up, the command, the words a clear refusal must contain, extra checks.

    ``accept(ctx, result)`` -> note: where exit code 0 can be right, says whether it was (a note
    string: ok; None: silent). ``keep(ctx, result)`` -> problems: files of an earlier run that must
    survive (any problem: lost). ``forbid(ctx, result)`` -> side effects a refusal must not have
    (e.g. a folder created; any: silent). ``runner`` replaces the single command (signal cases).

    What a case needs (tests/test_bad_inputs.py runs the :attr:`fast` ones): ``needs_run``: a copy
    of the shared tiny run; ``trains``: the command may rightly train (at least a round);
    ``needs_caiso``: the real CAISO workbook (:func:`find_caiso`).
    """

    name: str
    group: str
    expected: str
    args: list[str] | Callable[[Ctx], list[str]] = field(default_factory=list)
    words: str = ""
    setup: Callable[[Ctx], None] | None = None
    accept: Callable[[Ctx, Result], str | None] | None = None
    keep: Callable[[Ctx, Result], list[str]] | None = None
    forbid: Callable[[Ctx, Result], list[str]] | None = None
    timeout: float = 240
    runner: Callable[[Ctx], tuple[str, str]] | None = None
    needs_run: bool = False
    trains: bool = False
    needs_caiso: bool = False

    @property
    def fast(self) -> bool:
        """No training round: no shared tiny run, no training expected of the command, no signal runner."""
        return not (self.needs_run or self.trains or self.runner is not None)


def first_line(res: Result) -> str:
    lines = [ln.strip() for ln in res.out.splitlines() if ln.strip()]
    if not lines:
        return "(no output)"
    if TRACEBACK in res.out:
        exc = [ln for ln in lines if re.match(r"^[\w.]+(Error|Exception|Interrupt|Exit)\b", ln)]
        return (exc[-1] if exc else lines[-1])[:160]
    for ln in lines:
        if re.search(r"\berror\b", ln, re.I):
            return ln[:160]
    return lines[0][:160]


def classify(case: Case, ctx: Ctx, res: Result) -> tuple[str, str]:
    if res.timed_out:
        return "hang", f"no exit within {case.timeout:.0f} s"
    if case.keep is not None:
        problems = case.keep(ctx, res)
        if problems:
            return "lost", "; ".join(problems)[:200]
    if TRACEBACK in res.out:
        return "traceback", first_line(res)
    if case.forbid is not None:
        effects = case.forbid(ctx, res)
        if effects:
            return "silent", "; ".join(effects) + f" (exit {res.rc}): " + first_line(res)
    if res.rc == 0:
        note = case.accept(ctx, res) if case.accept else None
        if note is not None:
            return "ok", note
        return "silent", "exit 0: " + first_line(res)
    if case.words and not re.search(case.words, res.text, re.I):
        return "silent", f"unclear (no /{case.words}/): " + first_line(res)
    return "clear", first_line(res)


# --------------------------------------------------------------------------- run-directory helpers
def file_hashes(run: Path) -> dict[str, str]:
    out = {}
    for p in sorted(run.rglob("*")):
        rel = p.relative_to(run).as_posix()
        if p.is_file() and (rel.split("/")[0] in ("checkpoints", "state") or
                            rel in ("metrics.csv", "rounds.csv", "run.json", "config.yaml")):
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def csv_rows(path: Path) -> list[list[str]]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.reader(f))


def remember(ctx: Ctx, run: Path) -> None:
    """Record what an earlier run holds (file hashes, table rows) before the command."""
    ctx.saved["hashes"] = file_hashes(run)
    ctx.saved["metrics"] = csv_rows(run / "metrics.csv")
    ctx.saved["rounds"] = csv_rows(run / "rounds.csv")
    ctx.saved["run"] = run


def unchanged(ctx: Ctx, _res: Result | None = None) -> list[str]:
    """Every remembered file is still there, byte for byte (a refused command must not touch the run)."""
    run, before = ctx.saved["run"], ctx.saved["hashes"]
    now = file_hashes(run)
    gone = [k for k in before if k not in now]
    changed = [k for k in before if k in now and now[k] != before[k] and k not in ctx.saved.get("corrupted", ())]
    return ([f"gone: {', '.join(gone[:4])}"] if gone else []) + ([f"changed: {', '.join(changed[:4])}"]
                                                                 if changed else [])


def rows_kept(ctx: Ctx, _res: Result | None = None) -> list[str]:
    """The earlier rounds' rows of metrics.csv / rounds.csv are all still there."""
    run = ctx.saved["run"]
    problems = []
    for name in ("metrics", "rounds"):
        before = ctx.saved[name]
        now = csv_rows(run / f"{name}.csv")
        missing = [r for r in before[1:] if r not in now[1:]]
        if before and (not now or now[0] != before[0]):
            problems.append(f"{name}.csv header changed or file gone")
        elif missing:
            problems.append(f"{name}.csv lost {len(missing)} of {len(before) - 1} earlier rows")
    return problems


def rows_kept_to_fallback(ctx: Ctx, res: Result | None = None) -> list[str]:
    """A resume that said it falls back ("continuing after round R") keeps the rows of rounds <= R and
    re-does the later ones once each; otherwise every earlier row must still be there."""
    m = re.search(r"continuing after round (\d+)", res.text if res is not None else "")
    if m is None:
        return rows_kept(ctx, res)
    fallback, run, problems = int(m.group(1)), ctx.saved["run"], []
    for name in ("metrics", "rounds"):
        before, now = ctx.saved[name], csv_rows(run / f"{name}.csv")
        kept = [r for r in before[1:] if r and int(r[0]) <= fallback]
        missing = [r for r in kept if r not in now[1:]]
        if missing:
            problems.append(f"{name}.csv lost {len(missing)} rows of rounds <= {fallback}")
        if name == "rounds" and [int(r[0]) for r in now[1:] if r] != sorted({int(r[0]) for r in now[1:] if r}):
            problems.append("rounds.csv holds a round twice")
    return problems


def both(*checks: Callable[[Ctx, Result], list[str]]) -> Callable[[Ctx, Result], list[str]]:
    return lambda ctx, res: [p for c in checks for p in c(ctx, res)]


def run_info(run: Path) -> dict[str, Any]:
    try:
        return dict(json.loads((run / "run.json").read_text()))
    except (OSError, ValueError):
        return {}


def truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: max(1, int(len(data) * keep))])


def bitflip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    for i in range(len(data) // 3, len(data) // 3 + 64, 8):  # inside the first stored array
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def corrupt_run(how: str, rel: str = "checkpoints/global_latest.npz") -> Callable[[Ctx], None]:
    def setup(ctx: Ctx) -> None:
        run = ctx.run_copy()
        {"truncate": truncate, "bitflip": bitflip,
         "garbage": lambda p: p.write_bytes(b"\x00\x13not a checkpoint\xff" * 7),
         "delete": lambda p: p.unlink()}[how](run / rel)
        remember(ctx, run)
        ctx.saved["corrupted"] = (rel,)

    return setup


def resumed_ok(rounds: int) -> Callable[[Ctx, Result], str | None]:
    def accept(ctx: Ctx, _res: Result) -> str | None:
        info = run_info(ctx.saved["run"])
        if info.get("status") == "completed" and int(info.get("rounds_completed", -1)) == rounds:
            return f"resumed to round {rounds}"
        return None

    return accept


def mentions(words: str, what: str) -> Callable[[Ctx, Result], str | None]:
    """Exit 0 is right only where the output says ``words`` (e.g. a warning)."""
    return lambda ctx, res: what if re.search(words, res.text, re.I) else None


# --------------------------------------------------------------------------- signal cases
def descendants(pid: int) -> set[int]:
    if psutil is not None:
        try:
            return {c.pid for c in psutil.Process(pid).children(recursive=True)}
        except psutil.Error:
            return set()
    out = subprocess.run(["ps", "-eo", "pid=,ppid="], capture_output=True, text=True).stdout
    kids: dict[int, list[int]] = {}
    for line in out.splitlines():
        a, b = map(int, line.split())
        kids.setdefault(b, []).append(a)
    seen, todo = set(), [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            if c not in seen:
                seen.add(c)
                todo.append(c)
    return seen


def alive(pids: set[int], pgid: int) -> dict[int, str]:
    """The given pids and members of process group ``pgid`` still running (zombies excluded)."""
    found: dict[int, str] = {}
    if psutil is not None:
        for p in psutil.process_iter(["pid", "name", "status"]):
            try:
                if p.info["status"] == psutil.STATUS_ZOMBIE:
                    continue
                if p.pid in pids or os.getpgid(p.pid) == pgid:
                    found[p.pid] = p.info["name"]
            except (psutil.Error, ProcessLookupError, PermissionError):
                continue
        return found
    out = subprocess.run(["ps", "-eo", "pid=,pgid=,stat=,comm="], capture_output=True, text=True).stdout
    for line in out.splitlines():
        pid, pg, stat, comm = line.split(None, 3)
        if not stat.startswith("Z") and (int(pid) in pids or int(pg) == pgid):
            found[int(pid)] = comm
    return found


def signal_runner(sig: signal.Signals, rounds: int = 60) -> Callable[[Ctx], tuple[str, str]]:
    def run(ctx: Ctx) -> tuple[str, str]:
        cfg = ctx.config({"federation": {"num_rounds": rounds}})
        run_dir = ctx.dir / "run"
        log = (ctx.dir / "train.log").open("wb")
        p = subprocess.Popen([sys.executable, "-m", "fedcharge.cli", "train", "--out", "run", "-c", str(cfg)],
                             cwd=ctx.dir, env=ctx.env, stdout=log, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, start_new_session=True)
        try:
            t0 = time.time()
            while time.time() - t0 < 180 and p.poll() is None:
                if len(csv_rows(run_dir / "rounds.csv")) >= 2:
                    break
                time.sleep(0.2)
            if p.poll() is not None:
                return "error", f"train ended (rc {p.returncode}) before its first round was seen"
            if len(csv_rows(run_dir / "rounds.csv")) < 2:
                return "error", "no round completed within 180 s"
            kids = descendants(p.pid)
            remember(ctx, run_dir)
            if sig == signal.SIGINT:
                os.killpg(p.pid, sig)  # Ctrl-C: the terminal signals the whole foreground group
            else:
                os.kill(p.pid, sig)  # kill / a job scheduler: the main process only
            t_sig = time.time()
            try:
                rc = p.wait(20)
            except subprocess.TimeoutExpired:
                try:
                    p.wait(40)
                    late = f"exited (rc {p.returncode}) {time.time() - t_sig:.0f} s after it"
                except subprocess.TimeoutExpired:
                    late = "still running 60 s after it"
                info = run_info(run_dir)
                return "hang", f"not gone 20 s after {sig.name}: {late}; run.json status {info.get('status')!r}"
            exit_s = time.time() - t_sig
            time.sleep(2)
            left = alive(kids, p.pid)
        finally:
            if p.poll() is None:
                kill_group(p.pid)
                p.wait()
            log.close()
        for pid in left:  # processes this case started, by id
            try:
                os.kill(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        out = (ctx.dir / "train.log").read_text(errors="replace")
        info = run_info(run_dir)
        done_before = int(info.get("rounds_completed", 0))  # rows of a round cut short may be redone
        for name in ("metrics", "rounds"):
            rows = ctx.saved[name]
            ctx.saved[name] = rows[:1] + [r for r in rows[1:] if r and r[0].isdigit() and int(r[0]) <= done_before]
        notes = [f"rc {rc} after {exit_s:.1f} s", f"run.json status {info.get('status')!r}"]
        if left:
            names = Counter(left.values())
            return "hang", f"{len(left)} child processes left ({', '.join(f'{n}x{k}' for k, n in names.items())}); " \
                           + "; ".join(notes)
        lost = rows_kept(ctx)
        if info.get("status") == "running" or not info:
            lost.append(f"run.json says {info.get('status')!r} after the process ended")
        res = ctx.cli(["train", "--resume", "run"], timeout=240)
        if res.timed_out:
            return "hang", "the --resume did not finish in 240 s; " + "; ".join(notes)
        info2 = run_info(run_dir)
        if res.rc != 0 or info2.get("status") != "completed" or int(info2.get("rounds_completed", -1)) != rounds:
            lost.append(f"--resume rc {res.rc}, status {info2.get('status')!r}, "
                        f"rounds {info2.get('rounds_completed')}: {first_line(res)}")
        lost += rows_kept(ctx)
        if lost:
            return "lost", "; ".join(lost + notes)[:240]
        if TRACEBACK in out:
            return "traceback", "interrupt printed a traceback; " + "; ".join(notes)
        if rc == 0:
            return "silent", "exit 0 on an interrupted run; " + "; ".join(notes)
        if not re.search(r"interrupt|resume", out, re.I):
            return "silent", "no word on the interruption; " + "; ".join(notes)
        return "clear", "; ".join(notes) + f"; resumed to round {rounds}"

    return run


# --------------------------------------------------------------------------- the cases
def _png() -> bytes:
    for p in sorted((REPO / "docs/figures").glob("*.png")):
        return p.read_bytes()
    return b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 8


def _series_csv(times: list[str], prices: list[str]) -> str:
    return "time,price_usd_per_mwh\n" + "".join(f"{t},{p}\n" for t, p in zip(times, prices))


def _hours(n: int, fmt: str = "%Y-%m-%d %H:%M:%S", start: str = "2017-01-02 00:00:00",
           utc_offset: str = "") -> list[str]:
    import datetime as dt

    t0 = dt.datetime.fromisoformat(start)
    return [(t0 + dt.timedelta(hours=h)).strftime(fmt) + utc_offset for h in range(n)]


def naive_check(ctx: Ctx, res: Result) -> str | None:
    m = re.search(r"\d+ hours, (\S+ \S+) \.\.", res.text)
    if m and m.group(1).startswith("2017-01-02 00:00:00-08:00"):
        return "read in the configured zone (00:00 local -> 00:00-08:00)"
    ctx.notes.append(f"naive 2017-01-02 00:00 landed on {m.group(1) if m else '?'}")
    return None


def not_created(name: str) -> Callable[[Ctx, Result], list[str]]:
    return lambda ctx, res: [f"{name}/ was created"] if (ctx.dir / name).exists() else []


def cfg_case(name: str, over: dict[str, Any], words: str, expected: str = "", **kw: Any) -> Case:
    """A config fault, tried by `train` (the command a user runs first) on the tiny config + ``over``."""
    return Case(name, "config", expected or f"refuse, naming {words}", words=words,
                setup=lambda ctx: ctx.saved.update(cfg=ctx.config(over)),
                args=lambda ctx: ["train", "--out", "run", "-c", ctx.saved["cfg"]], **kw)


def raw_cfg_case(name: str, text: str | bytes | Callable[[Ctx], str | bytes], words: str, expected: str = "",
                 args: list[str] | None = None, **kw: Any) -> Case:
    def setup(ctx: Ctx) -> None:
        data = text(ctx) if callable(text) else text
        ctx.saved["cfg"] = ctx.write("cfg.yaml", data)

    return Case(name, "config", expected or f"refuse, naming {words}", words=words, setup=setup,
                args=lambda ctx: (args or ["train", "--out", "run"]) + ["-c", ctx.saved["cfg"]], **kw)


def tiny_text() -> str:
    return yaml.safe_dump(TINY, sort_keys=False)


def build_cases() -> list[Case]:
    cases: list[Case] = []
    add = cases.append

    # ---------------------------------------------------------------- config
    add(cfg_case("unknown key sac.batchsize", {"sac": {"batchsize": 16}}, r"batchsize"))
    add(cfg_case("sac.batch_size: 'big'", {"sac": {"batch_size": "big"}}, r"batch_size"))
    add(cfg_case("sac.batch_size: true", {"sac": {"batch_size": True}}, r"batch_size"))
    add(cfg_case("sac.batch_size: 0", {"sac": {"batch_size": 0}}, r"batch_size"))
    add(cfg_case("sac.buffer_size: -5", {"sac": {"buffer_size": -5}}, r"buffer_size"))
    add(cfg_case("sac.actor_hidden: [0, 32]", {"sac": {"actor_hidden": [0, 32]}}, r"actor_hidden"))
    add(cfg_case("sac.critic_hidden: [-4]", {"sac": {"critic_hidden": [-4]}}, r"critic_hidden"))
    add(cfg_case("federation.num_rounds: 0", {"federation": {"num_rounds": 0}}, r"num_rounds"))
    add(cfg_case("federation.num_rounds: -3", {"federation": {"num_rounds": -3}}, r"num_rounds"))
    add(cfg_case("buffer_size 8 < batch_size 16", {"sac": {"buffer_size": 8}},
                 r"buffer_size.*batch_size|batch_size.*buffer_size"))
    add(cfg_case("sac.log_std_bounds reversed", {"sac": {"log_std_bounds": [2.0, -20.0]}}, r"log_std_bounds"))
    add(cfg_case("battery.capacity_kwh: .inf", {"battery": {"capacity_kwh": float("inf")}}, r"capacity_kwh"))
    add(cfg_case("reward.sigma_p: .nan", {"reward": {"sigma_p": float("nan")}}, r"sigma_p"))
    add(cfg_case("threshold quantiles reversed",
                 {"evaluation": {"threshold_low_quantile": 0.8, "threshold_high_quantile": 0.2}}, r"quantile"))
    add(cfg_case("battery.a_min: +0.1", {"battery": {"a_min": 0.1}}, r"a_min"))
    add(cfg_case("observation.price_history_h > prices.history_h", {"observation": {"price_history_h": 40}},
                 r"price_history_h"))
    add(cfg_case("federation.eval_every: -1", {"federation": {"eval_every": -1}}, r"eval_every"))
    add(cfg_case("sac.gamma: 1.5", {"sac": {"gamma": 1.5}}, r"gamma"))
    add(cfg_case("users.types: []", {"users": {"types": []}}, r"types"))
    add(cfg_case("sac.num_threads: 0", {"sac": {"num_threads": 0}}, r"num_threads"))
    add(cfg_case("federation.secagg in local mode", {"federation": {"secagg": {"enabled": True}, "mode": "local"}},
                 r"secagg needs mode 'federated'"))
    add(cfg_case("federation.secagg with 2 clients a round",
                 {"fleet": {"size": 4}, "federation": {"secagg": {"enabled": True}, "fraction_train": 0.5}},
                 r"at least 3 clients a round"))
    add(cfg_case("federation.secagg.clipping_range: 0", {"federation": {"secagg": {"clipping_range": 0}}},
                 r"clipping_range"))
    add(cfg_case("sac.device: nosuch", {"sac": {"device": "nosuch"}}, r"device"))
    add(cfg_case("sac.device: cuda (no GPU)", {"sac": {"device": "cuda"}}, r"cuda",
                 accept=lambda ctx, res: "trained on a CUDA device" if "cuda" in res.text.lower() else None,
                 trains=gpu_maybe()))  # where there is a GPU, training on it is right
    add(cfg_case("prices.timezone: Mars/Phobos", {"prices": {"timezone": "Mars/Phobos"}}, r"timezone|Mars/Phobos"))
    add(cfg_case("federation.agents: unknown user type", {"federation": {"agents": ["standard", "nosuchuser"]}},
                 r"nosuchuser"))
    add(cfg_case("prices.path missing", {"prices": {"source": "caiso", "path": "nosuch_prices.xlsx"}},
                 r"nosuch_prices\.xlsx"))
    add(Case("prices.path: a PNG renamed .xlsx", "config", "refuse, naming fake_prices.xlsx",
             words=r"fake_prices\.xlsx",
             setup=lambda ctx: (ctx.write("fake_prices.xlsx", _png()),
                                ctx.saved.update(cfg=ctx.config({"prices": {"source": "caiso",
                                                                            "path": "fake_prices.xlsx"}}))),
             args=lambda ctx: ["train", "--out", "run", "-c", ctx.saved["cfg"]]))
    add(Case("prices.region unknown (real workbook)", "config", "refuse, naming the region", words=r"DLAP_NOSUCH",
             setup=lambda ctx: ctx.saved.update(cfg=ctx.config({"prices": {
                 "source": "caiso", "path": str(ctx.caiso or "CAISO-workbook-not-found.xlsx"),
                 "region": "DLAP_NOSUCH-APND"}})),
             args=lambda ctx: ["train", "--out", "run", "-c", ctx.saved["cfg"]], timeout=180, needs_caiso=True))
    add(cfg_case("prices.model_params missing", {"prices": {"model_params": "nosuch_params.json"}},
                 r"nosuch_params\.json"))
    add(raw_cfg_case("empty YAML file", "", r"empty", "refuse, or say the file is empty",
                     args=["train", "--out", "run", "--rounds", "1"], timeout=180, trains=True,
                     accept=mentions(r"empty", "ran the defaults, saying the file is empty")))
    add(raw_cfg_case("YAML is a list", "- sac\n- batch_size\n", r"mapping|list"))
    add(raw_cfg_case("duplicate key federation.num_rounds",
                     lambda ctx: tiny_text().replace("num_rounds: 2", "num_rounds: 1\n  num_rounds: 2"),
                     r"duplicate"))
    add(raw_cfg_case("non-UTF-8 bytes", lambda ctx: tiny_text().encode() + b"# caf\xe9 \xff\xfe\n",
                     r"cfg\.yaml.*(utf|decode|encod)|(utf|decode|encod).*cfg\.yaml"))
    add(raw_cfg_case("YAML syntax error", "sac:\n  batch_size: [16\nfederation: {\n", r"YAML|cfg\.yaml"))
    add(Case("missing config file", "config", "refuse, naming the file", words=r"nosuch\.yaml",
             args=["train", "--out", "run", "-c", "nosuch.yaml"]))
    add(Case("config is a folder", "config", "refuse, naming it", words=r"confdir",
             setup=lambda ctx: (ctx.dir / "confdir").mkdir(), args=["train", "--out", "run", "-c", "confdir"]))

    # ---------------------------------------------------------------- price CSV
    def csv_case(name: str, make: Callable[[], str], words: str, expected: str = "", **kw: Any) -> Case:
        return Case(name, "price-csv", expected or f"refuse, naming {words}", words=words,
                    setup=lambda ctx: ctx.write("prices.csv", make()),
                    args=["prices", "show", "prices.csv"], **kw)

    n = 24 * 5
    add(csv_case("naive timestamps", lambda: _series_csv(_hours(n), [str(h % 24) for h in range(n)]),
                 r"offset|time ?zone|naive", "refuse, or read the times in prices.timezone",
                 accept=naive_check))
    add(csv_case("a gap of 3 hours",
                 lambda: _series_csv((t := _hours(n, "%Y-%m-%dT%H:%M:%S", utc_offset="-08:00"))[:50] + t[53:],
                                     ["30"] * (n - 3)), r"gap|missing"))
    add(csv_case("non-numeric price",
                 lambda: _series_csv(_hours(n, "%Y-%m-%dT%H:%M:%S", utc_offset="-08:00"),
                                     ["30"] * 10 + ["abc"] + ["30"] * (n - 11)), r"abc|not a number"))
    add(csv_case("price 'inf'",
                 lambda: _series_csv(_hours(n, "%Y-%m-%dT%H:%M:%S", utc_offset="-08:00"),
                                     ["30"] * 10 + ["inf"] + ["30"] * (n - 11)), r"line 12|inf|finite"))
    add(csv_case("duplicate timestamp",
                 lambda: _series_csv((t := _hours(n, "%Y-%m-%dT%H:%M:%S", utc_offset="-08:00"))[:20] + [t[19]] + t[20:],
                                     ["30"] * (n + 1)), r"duplicate|twice|repeated"))
    add(csv_case("header only", lambda: "time,price_usd_per_mwh\n", r"empty|no (rows|data|prices|hours)"))
    add(Case("prices show: missing file", "price-csv", "refuse, naming the file", words=r"nosuch\.csv",
             args=["prices", "show", "nosuch.csv"]))

    # ---------------------------------------------------------------- run directories
    def rd(name: str, expected: str, args: list[str] | Callable[[Ctx], list[str]], words: str,
           setup: Callable[[Ctx], None] | None = None, **kw: Any) -> Case:
        kw.setdefault("needs_run", True)  # the cases that need no shared run say needs_run=False
        return Case(name, "run-dir", expected, args=args, words=words, setup=setup, **kw)

    def fresh_copy(ctx: Ctx) -> None:
        remember(ctx, ctx.run_copy())

    add(rd("train --out on an existing run (no --resume)", "refuse; the earlier run untouched",
           lambda ctx: ["train", "--out", "run", "-c", ctx.config(), "--rounds", "1"], r"exist|resume|already",
           fresh_copy, keep=unchanged))
    add(rd("--resume a missing dir", "refuse, naming it; not create it", ["train", "--resume", "nosuch_run"],
           r"nosuch_run", forbid=not_created("nosuch_run"), needs_run=False))
    add(rd("--resume, latest global checkpoint truncated", "refuse naming the file, or resume from round 2's",
           ["train", "--resume", "run", "--rounds", "3"], r"global_latest|checkpoint|npz",
           corrupt_run("truncate"), keep=rows_kept, accept=resumed_ok(3), timeout=180))
    add(rd("--resume, agent state file corrupt", "refuse naming the file, or resume from the older state",
           ["train", "--resume", "run", "--rounds", "3"], r"agent_0_r0002|state",
           corrupt_run("garbage", "state/agent_0_r0002.pt"), keep=rows_kept_to_fallback, accept=resumed_ok(3),
           timeout=180))
    add(rd("--resume, run.json truncated", "refuse naming run.json; earlier rows kept",
           ["train", "--resume", "run", "--rounds", "3"], r"run\.json",
           corrupt_run("truncate", "run.json"), keep=rows_kept, timeout=180))
    add(rd("--resume, state/ deleted", "refuse, or resume saying the agents' states are gone",
           ["train", "--resume", "run", "--rounds", "3"], r"state",
           lambda ctx: (fresh_copy(ctx), shutil.rmtree(ctx.saved["run"] / "state")), keep=rows_kept_to_fallback,
           accept=lambda ctx, res: (resumed_ok(3)(ctx, res) if re.search(r"state", res.text, re.I) else None),
           timeout=180))
    add(rd("--resume --rounds 1 (< rounds completed)", "refuse or do nothing; round 2 kept",
           ["train", "--resume", "run", "--rounds", "1"], r"round|already",
           fresh_copy, keep=both(rows_kept, lambda ctx, res: [x for x in unchanged(ctx, res) if "checkpoints" in x]),
           accept=lambda ctx, res: "nothing to do, run kept" if int(run_info(ctx.saved["run"]).get(
               "rounds_completed", -1)) >= 2 else None, timeout=180))
    add(rd("--resume with another --mode", "refuse, naming the mode", ["train", "--resume", "run", "--mode", "local"],
           r"mode", fresh_copy, keep=unchanged))
    add(rd("--out under a regular file", "refuse, naming the path",
           lambda ctx: ["train", "--out", "afile/run", "-c", ctx.config()], r"afile",
           lambda ctx: ctx.write("afile", "I am a file\n"), needs_run=False))
    add(rd("evaluate a mistyped run dir", "refuse, naming it; not create it",
           lambda ctx: ["evaluate", "runz", "-c", ctx.config(), "--controllers", "uncontrolled"], r"runz",
           forbid=not_created("runz"), needs_run=False))
    for cmd, extra in (("evaluate", ["--controllers", "uncontrolled,policy"]), ("simulate-week", []),
                       ("report", [])):
        for how in ("truncate", "bitflip"):
            damaged = "truncated" if how == "truncate" else "bit-flipped"
            add(rd(f"{cmd}: global_latest.npz {damaged}", "refuse, naming the checkpoint", [cmd, "run", *extra],
                   r"global_latest|checkpoint|npz", corrupt_run(how), keep=unchanged, timeout=180))
    add(rd("evaluate: policy.json deleted", "refuse, naming policy.json",
           ["evaluate", "run", "--controllers", "uncontrolled,policy"], r"policy\.json",
           corrupt_run("delete", "checkpoints/policy.json")))
    add(rd("evaluate: config.yaml deleted", "refuse (the run's config is gone), naming config.yaml",
           ["evaluate", "run", "--controllers", "uncontrolled,policy"], r"config\.yaml",
           corrupt_run("delete", "config.yaml"), timeout=240))
    add(rd("evaluate: config.yaml corrupt", "refuse, naming config.yaml",
           ["evaluate", "run", "--controllers", "uncontrolled"], r"config\.yaml",
           corrupt_run("garbage", "config.yaml")))
    add(rd("simulate-week: config.yaml deleted", "refuse, naming config.yaml", ["simulate-week", "run"],
           r"config\.yaml", corrupt_run("delete", "config.yaml"), timeout=180))
    add(rd("report: config.yaml corrupt", "refuse, naming config.yaml", ["report", "run", "--no-compute"],
           r"config\.yaml", corrupt_run("garbage", "config.yaml")))
    add(rd("evaluate --controllers ','", "refuse: no controller named", ["evaluate", "run", "--controllers", ","],
           r"controller", fresh_copy))
    add(rd("evaluate --controllers nosuch", "refuse, naming it", ["evaluate", "run", "--controllers", "nosuch"],
           r"nosuch", fresh_copy))
    add(rd("evaluate --controllers policy on a dir without checkpoints", "refuse: no trained policy",
           lambda ctx: ["evaluate", "empty", "-c", ctx.config(), "--controllers", "policy"],
           r"checkpoint|policy", lambda ctx: (ctx.dir / "empty").mkdir(), needs_run=False))
    add(rd("simulate-week --controller nosuch", "refuse, naming it", ["simulate-week", "run", "--controller", "nosuch"],
           r"nosuch", fresh_copy))
    add(rd("train --rounds -1", "refuse, naming rounds", lambda ctx: ["train", "--out", "run", "-c", ctx.config(),
                                                                     "--rounds", "-1"], r"rounds",
           forbid=not_created("run"), needs_run=False))
    add(rd("train --mode nosuch", "refuse, naming the mode",
           lambda ctx: ["train", "--out", "run", "-c", ctx.config(), "--mode", "nosuch"], r"mode.*nosuch|nosuch.*mode",
           needs_run=False))
    add(rd("train --runtime nosuch", "refuse, naming the runtime",
           lambda ctx: ["train", "--out", "run", "-c", ctx.config(), "--runtime", "nosuch"], r"runtime",
           needs_run=False))
    add(rd("train --runtime nosuch on an existing run", "refuse; the earlier run untouched",
           lambda ctx: ["train", "--out", "run", "-c", ctx.config(), "--runtime", "nosuch"], r"runtime|exist|resume",
           fresh_copy, keep=unchanged))
    add(rd("report --out into a missing folder", "create the folder, or refuse naming it",
           ["report", "run", "--no-compute", "--out", "nodir/sub/r.html"], r"nodir", fresh_copy,
           accept=lambda ctx, res: "folder created, report written" if (ctx.dir / "nodir/sub/r.html").is_file()
           else None))
    add(rd("plot training on a dir without metrics", "refuse, naming metrics.csv", ["plot", "training", "empty"],
           r"metrics", lambda ctx: (ctx.dir / "empty").mkdir(), needs_run=False))
    add(rd("plot training: metrics.csv header only", "refuse: no rows", ["plot", "training", "run"],
           r"metrics|no (rows|data)|empty",
           lambda ctx: (fresh_copy(ctx), (ctx.saved["run"] / "metrics.csv").write_text(
               ctx.saved["metrics"][0] and ",".join(ctx.saved["metrics"][0]) + "\n"))))

    # ---------------------------------------------------------------- signals
    add(Case("SIGINT (Ctrl-C) during train, then --resume", "signal",
             "exit <= 20 s, run.json not 'running', no children left, --resume completes",
             runner=signal_runner(signal.SIGINT)))
    add(Case("SIGTERM during train, then --resume", "signal",
             "exit <= 20 s, run.json not 'running', no children left, --resume completes",
             runner=signal_runner(signal.SIGTERM)))

    # ---------------------------------------------------------------- prices / demo commands
    def truncated_workbook(ctx: Ctx) -> None:
        if ctx.caiso is None:
            raise RuntimeError("the CAISO workbook is not available")
        dst = ctx.dir / "caiso_truncated.xlsx"
        shutil.copyfile(ctx.caiso, dst)
        truncate(dst, 0.5)

    add(Case("prices show: truncated workbook", "prices", "refuse, naming the file", words=r"caiso_truncated",
             setup=truncated_workbook, args=["prices", "show", "caiso_truncated.xlsx"], needs_caiso=True))
    add(Case("prices fit: a text file named .xlsx", "prices", "refuse, naming the file", words=r"notes\.xlsx",
             setup=lambda ctx: ctx.write("notes.xlsx", "these are my notes, not a workbook\n"),
             args=["prices", "fit", "notes.xlsx"]))
    add(Case("prices fit: a PNG", "prices", "refuse, naming the file", words=r"picture",
             setup=lambda ctx: ctx.write("picture.png", _png()), args=["prices", "fit", "picture.png"]))
    add(Case("prices show --region nosuch (real workbook)", "prices", "refuse, naming the region",
             words=r"NOSUCH", args=lambda ctx: ["prices", "show", str(ctx.caiso or "missing-workbook.xlsx"),
                                                "--region", "NOSUCH"], timeout=180, needs_caiso=True))
    add(Case("prices show --fill-gaps -1", "prices", "refuse, naming fill-gaps", words=r"fill",
             setup=lambda ctx: ctx.write("prices.csv", _series_csv(_hours(48, "%Y-%m-%dT%H:%M:%S",
                                                                          utc_offset="-08:00"), ["30"] * 48)),
             args=["prices", "show", "prices.csv", "--fill-gaps", "-1"],
             accept=None))
    add(Case("demo --controller nosuch", "prices", "refuse, naming it", words=r"nosuch",
             args=lambda ctx: ["demo", "-c", ctx.config(), "--controller", "nosuch"]))
    return cases


def fast_cases() -> list[Case]:
    """The cases that need no training round (:attr:`Case.fast`), in :func:`build_cases` order."""
    return [c for c in build_cases() if c.fast]


# --------------------------------------------------------------------------- main
def make_base_run(root: Path, env: dict[str, str]) -> tuple[Path | None, str]:
    base = root / "base"
    base.mkdir()
    (base / "cfg.yaml").write_text(yaml.safe_dump(TINY, sort_keys=False))
    res = run_cli(["train", "--out", "run", "-c", "cfg.yaml"], base, env, timeout=300)
    ok = res.rc == 0 and run_info(base / "run").get("status") == "completed"
    return (base / "run" if ok else None), f"{res.wall_s:.1f} s" + ("" if ok else f", FAILED: {first_line(res)}")


def run_case(case: Case, root: Path, i: int, base_run: Path | None, caiso: Path | None,
             env: dict[str, str]) -> dict[str, Any]:
    d = root / f"case{i:02d}"
    d.mkdir()
    ctx = Ctx(d, base_run, caiso, env)
    t0 = time.time()
    try:
        if case.runner is not None:
            outcome, msg = case.runner(ctx)
        else:
            if case.setup:
                case.setup(ctx)
            args = case.args(ctx) if callable(case.args) else case.args
            res = ctx.cli([str(a) for a in args], timeout=case.timeout)
            (d / "output.txt").write_text(res.out)
            outcome, msg = classify(case, ctx, res)
    except Exception as exc:  # the benchmark's own failure: never stops the other cases
        outcome, msg = "error", f"{type(exc).__name__}: {exc}"
    if ctx.notes:
        msg = f"{msg} [{'; '.join(ctx.notes)}]"
    return {"case": case.name, "group": case.group, "expected": case.expected, "outcome": outcome,
            "message": msg, "wall_s": round(time.time() - t0, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", help="run only the cases whose name or group contains this (case-insensitive)")
    ap.add_argument("--keep", type=Path, help="keep every case's folder under this directory")
    ap.add_argument("--json", type=Path, help="write the outcomes as JSON")
    ap.add_argument("--jobs", type=int, default=2, help="cases run side by side (the signal cases run alone)")
    opts = ap.parse_args()

    from rich.console import Console
    from rich.table import Table

    console = Console(width=None if sys.stdout.isatty() else 200)
    cases = build_cases()
    if opts.only:
        cases = [c for c in cases if opts.only.lower() in f"{c.name} {c.group}".lower()]
    if opts.keep:
        opts.keep.mkdir(parents=True, exist_ok=True)
        root = Path(tempfile.mkdtemp(prefix="bad_inputs-", dir=opts.keep))
    else:
        root = Path(tempfile.mkdtemp(prefix="fcbad-"))
    cache = root / "cache"
    cache.mkdir()
    env = cli_env(cache)
    caiso = find_caiso()
    t0 = time.time()
    results: list[dict[str, Any]] = []
    wall = 0.0
    try:
        needs_run = any(c.group in ("run-dir",) for c in cases)
        base_run, note = make_base_run(root, env) if needs_run else (None, "not needed")
        console.print(f"[dim]{len(cases)} cases; shared tiny run: {note}; CAISO workbook: {caiso or 'not found'}[/]")
        done = 0

        def one(i: int) -> dict[str, Any]:
            nonlocal done
            r = run_case(cases[i], root, i, base_run, caiso, env)
            done += 1
            console.print(f"[dim]{done:>2}/{len(cases)} {r['outcome']:<9} {r['wall_s']:>6.1f} s  {cases[i].name}[/]")
            return r

        side = [i for i, c in enumerate(cases) if c.runner is None]
        alone = [i for i, c in enumerate(cases) if c.runner is not None]  # timing-sensitive: nothing beside them
        by_index: dict[int, dict[str, Any]] = {}
        with ThreadPoolExecutor(max(1, opts.jobs)) as pool:
            by_index.update(zip(side, pool.map(one, side)))
        by_index.update({i: one(i) for i in alone})
        results = [by_index[i] for i in sorted(by_index)]
    finally:
        wall = time.time() - t0
        if not opts.keep:
            shutil.rmtree(root, ignore_errors=True)

    table = Table(title=f"fedcharge: {len(results)} bad inputs and faults ({wall:.0f} s)", show_lines=False)
    for col in ("case", "group", "expected", "outcome", "message"):
        table.add_column(col, overflow="fold")
    style = {"ok": "green", "clear": "green", "traceback": "red", "silent": "yellow", "lost": "bold red",
             "hang": "magenta", "error": "dim"}
    for r in results:
        table.add_row(r["case"], r["group"], r["expected"], f"[{style[r['outcome']]}]{r['outcome']}[/]", r["message"])
    console.print(table)
    counts = Counter(r["outcome"] for r in results)
    console.print("  ".join(f"{o}: {counts.get(o, 0)}" for o in OUTCOMES)
                  + f"   | passing (ok + clear): {sum(counts.get(o, 0) for o in PASSING)}/{len(results)}"
                  + f"   | wall {wall:.0f} s")
    if opts.keep:
        console.print(f"case folders kept in {root}")
    if opts.json:
        opts.json.parent.mkdir(parents=True, exist_ok=True)
        opts.json.write_text(json.dumps({"wall_s": round(wall, 1), "counts": {o: counts.get(o, 0) for o in OUTCOMES},
                                         "cases": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
