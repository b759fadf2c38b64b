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

Each case names its class of bad input (``Case.klass``, :data:`KLASSES`); the end of the output
counts the outcomes by class. Classes 1-5 need no training round (a run directory they read is
written without one: :func:`checkpoint_run`); classes 6 (SIGINT, SIGTERM, SIGKILL at each stage,
then resume, evaluate and report) and 7 (two commands at once on one run directory) train.
``--in-process`` runs the fast cases' commands inside this process through typer's ``CliRunner``
(tests/test_bad_inputs.py runs every fast case so, and a sample of them as subprocesses too).

    python benchmarks/bad_inputs.py [--only SUBSTR] [--fast | --slow] [--in-process] [--keep DIR] [--json OUT]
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
    "hybrid": {"enabled": False},  # the policy alone: a tiny run stays seconds (the hybrid's inputs: test_hybrid)
}


def find_caiso() -> Path | None:
    env = os.environ.get("FEDCHARGE_CAISO_XLSX")
    for p in ([Path(env)] if env else []) + [REPO.parent / "shared/data" / CAISO_NAME,
                                             REPO.parent.parent / "shared/data" / CAISO_NAME]:
        if p.is_file():
            return p
    return None


def gpu_maybe() -> bool:
    """Whether this machine may have an NVIDIA GPU (cheap: no jax import)."""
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


def run_cli_in_process(args: list[str], cwd: Path) -> Result:
    """The same command run inside this process by typer's ``CliRunner`` (``--in-process``): the ``fedcharge``
    app as ``python -m fedcharge.cli`` runs it, without the interpreter start and the imports each case's
    subprocess pays. An exception that escapes the app is written out as Python would print it."""
    import traceback

    from typer.testing import CliRunner

    from fedcharge.cli.main import app

    t0 = time.time()
    old = Path.cwd()
    os.chdir(cwd)
    try:
        res = CliRunner().invoke(app, args, catch_exceptions=True)
    finally:
        os.chdir(old)
    out, rc = res.output, res.exit_code
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        out += f"\n{TRACEBACK}\n" + "".join(traceback.format_exception(res.exception))
        rc = rc or 1
    return Result(rc, out, time.time() - t0)


def run_py_in_process(code: str, cwd: Path) -> Result:
    """``code`` run by ``exec`` in this process (``--in-process``), its output and an escaping exception's
    traceback as ``python -c`` would print them: exit 1 on an exception, else 0."""
    import contextlib
    import io
    import traceback

    t0 = time.time()
    buf = io.StringIO()
    old = Path.cwd()
    os.chdir(cwd)
    rc = 0
    try:
        with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
            try:
                exec(compile(code, "<string>", "exec"), {"__name__": "__main__"})
            except Exception as exc:
                buf.write(f"{TRACEBACK}\n" + "".join(traceback.format_exception(exc)))
                rc = 1
    finally:
        os.chdir(old)
    return Result(rc, buf.getvalue(), time.time() - t0)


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
    #: run the command inside this process (:func:`run_cli_in_process`), not as a subprocess
    in_process: bool = False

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
        if self.in_process:
            return run_cli_in_process(args, self.dir)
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
    #: the class of bad input the case stands for (the table by class); "" -> ``earlier:<group>``
    klass: str = ""
    #: a ``python -c`` program run instead of the CLI (the env API cases; :func:`classify_py`)
    code: str = ""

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
    if case.code:
        return classify_py(case, res)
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
           corrupt_run("garbage", "state/agent_0_r0002.npz"), keep=rows_kept_to_fallback, accept=resumed_ok(3),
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
            final = f"checkpoints/global_round_{TINY['federation']['num_rounds']:04d}.npz"  # what is scored
            add(rd(f"{cmd}: the final round's checkpoint {damaged}", "refuse, naming the checkpoint",
                   [cmd, "run", *extra], r"global_round|checkpoint|npz", corrupt_run(how, final), keep=unchanged,
                   timeout=180))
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
    cases += cases_by_class()
    for c in cases:
        c.klass = c.klass or f"earlier: {c.group}"
    return cases


# --------------------------------------------------------------------------- the cases by class
#: the classes of bad input (Case.klass) of the issue, in the order of the table by class
KLASSES = ("1 config: past a bound", "1 config: at a bound", "1 config: wrong type", "1 config: impossible combination",
           "2 price file: csv", "2 price file: xlsx", "3 outputs onto inputs", "4 env API",
           "5 run file: missing, truncated, garbled", "6 signals at each stage", "7 two commands at once")
#: the classes whose cases need no training round (tests/test_bad_inputs.py runs them), but class 5's
#: ``train --resume`` cases; 6 and 7 train
FAST_KLASSES = KLASSES[:9]


def run_py(code: str, cwd: Path, env: dict[str, str], timeout: float) -> Result:
    """``python -c code`` in ``cwd`` (the env API cases), classified by :func:`classify_py`."""
    t0 = time.time()
    with tempfile.TemporaryFile() as buf:
        p = subprocess.Popen([sys.executable, "-c", code], cwd=cwd, env=env, stdout=buf, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, start_new_session=True)
        try:
            rc: int | None = p.wait(timeout)
        except subprocess.TimeoutExpired:
            rc = None
        kill_group(p.pid)
        if rc is None:
            p.wait()
        buf.seek(0)
        out = buf.read().decode("utf-8", errors="replace")
    return Result(rc, out, time.time() - t0)


#: what a deliberate refusal of the API raises (ConfigError is a ValueError)
API_ERRORS = ("ValueError", "ConfigError")


def classify_py(case: Case, res: Result) -> tuple[str, str]:
    """A ``python -c`` case: the traceback of the user's own call is expected; its exception must be a
    ValueError / ConfigError (not an error from deep inside: TypeError, IndexError, ...) whose message
    names the problem (``case.words``); exit 0 (nothing raised) is silent."""
    if res.timed_out:
        return "hang", f"no exit within {case.timeout:.0f} s"
    lines = [ln.strip() for ln in res.out.splitlines() if ln.strip()]
    if res.rc == 0:
        return "silent", "exit 0, nothing raised: " + (lines[-1][:140] if lines else "(no output)")
    exc = [i for i, ln in enumerate(lines) if re.match(r"^[\w.]+(Error|Exception|Needed|Warning)\b:?", ln)]
    if not exc:
        return "silent", f"exit {res.rc}, no exception line: " + (lines[-1][:140] if lines else "(no output)")
    i = exc[-1]
    kind = re.match(r"^([\w.]+)", lines[i]).group(1).split(".")[-1]  # type: ignore[union-attr]
    if kind not in API_ERRORS:
        return "traceback", lines[i][:160]
    message = " ".join(lines[i:])
    if case.words and not re.search(case.words, message, re.I):
        return "silent", f"unclear (no /{case.words}/): " + lines[i][:140]
    return "clear", lines[i][:160]


def class_table(results: list[dict[str, Any]]) -> Any:
    """Outcome counts by class (Case.klass)."""
    from rich.table import Table

    order = list(KLASSES) + sorted({r["klass"] for r in results} - set(KLASSES))
    table = Table(title="outcomes by class", show_lines=False)
    for col in ("class", "cases", *OUTCOMES):
        table.add_column(col, justify="left" if col == "class" else "right")
    for k in order:
        rs = [r for r in results if r["klass"] == k]
        if rs:
            n = Counter(r["outcome"] for r in rs)
            table.add_row(k, str(len(rs)), *(str(n.get(o, 0)) if n.get(o) else "." for o in OUTCOMES))
    return table


def all_of(*patterns: str) -> str:
    """A regex that matches where every one of ``patterns`` does (in any order)."""
    return "".join(f"(?=.*?(?:{p}))" for p in patterns)


# ---- class 1: config fields at and past their bounds (generated from the pydantic constraints)
def _bounds(metadata: list[Any]) -> list[tuple[str, float]]:
    out = []
    for m in metadata:
        for kind in ("ge", "gt", "le", "lt"):
            v = getattr(m, kind, None)
            if v is not None and type(m).__name__.lower() == kind:
                out.append((kind, v))
    return out


def _scalar(annotation: Any) -> tuple[type | None, list[Any]]:
    """(int or float, the type's own constraints) of a number annotation (Optional included), else None."""
    import typing

    args = [a for a in typing.get_args(annotation) if a is not type(None)] if typing.get_origin(annotation) in (
        typing.Union, __import__("types").UnionType) else [annotation]
    if len(args) != 1:
        return None, []
    a = args[0]
    inner: list[Any] = []
    if typing.get_origin(a) is typing.Annotated:
        a, *extra = typing.get_args(a)
        inner = [m for e in extra for m in (getattr(e, "metadata", None) or [e])]
    return (a if a in (int, float) else None), inner


def config_numbers(model: Any = None, prefix: tuple[str | int, ...] = ()) -> list[dict[str, Any]]:
    """Every number of the config: {path, type, bounds, list} walking ``Config.model_fields``
    recursively (nested models, and the first entry of a list of models, e.g. users.types.0.home);
    ``list``: a list of numbers (a bound applies to each item: the case sets a one-item list)."""
    import typing

    from pydantic import BaseModel

    from fedcharge.config import Config

    model = model or Config
    out: list[dict[str, Any]] = []
    for name, f in model.model_fields.items():
        path = (*prefix, name)
        ann = f.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out += config_numbers(ann, path)
            continue
        if typing.get_origin(ann) is list:
            (item,) = typing.get_args(ann)
            if isinstance(item, type) and issubclass(item, BaseModel):
                out += config_numbers(item, (*path, 0))
                continue
            kind, inner = _scalar(item)
            if kind is not None and _bounds(inner):
                out.append({"path": path, "type": kind, "bounds": _bounds(inner), "list": True})
            continue
        kind, inner = _scalar(ann)
        if kind is not None:
            out.append({"path": path, "type": kind, "bounds": _bounds(list(f.metadata) + inner), "list": False})
    return out


def _past(kind: str, bound: float, typ: type) -> float:
    if kind in ("gt", "lt"):
        return typ(bound)
    step = 1 if typ is int else max(abs(float(bound)), 1.0) * 1e-6
    return typ(bound - step if kind == "ge" else bound + step)


def _overlay(path: tuple[str | int, ...], value: Any) -> dict[str, Any]:
    """The YAML overlay setting ``path`` (dotted; an int: an entry of a list, the others kept) to ``value``."""
    from fedcharge.config import Config

    if any(isinstance(p, int) for p in path):
        j = next(i for i, p in enumerate(path) if isinstance(p, int))
        owner: Any = Config()
        for p in path[:j]:
            owner = getattr(owner, str(p))
        items = [x.model_dump(mode="json") for x in owner]
        target = items[int(path[j])]
        for p in path[j + 1:-1]:
            target = target[p]
        target[path[-1]] = value
        value, path = items, path[:j]
    over: dict[str, Any] = {str(path[-1]): value}
    for p in reversed(path[:-1]):
        over = {str(p): over}
    return over


#: settings an at-a-bound value needs beside it to pass the cross-field validators (not the bound's fault)
AT_BOUND_FIXUPS: dict[str, dict[str, Any]] = {
    "sac.buffer_size": {"sac": {"batch_size": 1, "learning_starts": 0}},
    "evaluation.threshold_high_quantile": {"evaluation": {"threshold_low_quantile": 0.0}},
    "evaluation.threshold_low_quantile": {"evaluation": {"threshold_high_quantile": 1.0}},
}


#: an at-a-bound case for every this-many-th inclusive bound (the past-a-bound cases: every bound)
AT_BOUND_EVERY = 3
#: a wrong-type case for every this-many-th number field
TYPE_EVERY = 5


def bound_cases() -> list[Case]:
    """Class 1: a value just past each bound of each number field (refused, naming the dotted field) and,
    for every AT_BOUND_EVERY-th inclusive bound, the bound itself (accepted), both tried by ``config show``
    (the validation ``train`` runs first, without the risk of training on a value that slips through)."""
    cases, n_at = [], 0
    for f in config_numbers():
        dotted = ".".join(map(str, f["path"]))
        for kind, bound in f["bounds"]:
            bad = _past(kind, bound, f["type"])
            value = [bad] if f["list"] else bad
            cases.append(Case(
                f"bound: {dotted} = {value} (past {kind} {bound})", "config", f"refuse, naming {dotted}",
                words=re.escape(dotted).replace(r"\.0\.", r"(\.0\.|\[0\]\.?)"),
                setup=lambda ctx, over=_overlay(f["path"], value): ctx.saved.update(cfg=ctx.config(over)),
                args=lambda ctx: ["config", "show", "-c", ctx.saved["cfg"]], klass=KLASSES[0]))
            n_at += kind in ("ge", "le")
            if kind in ("ge", "le") and n_at % AT_BOUND_EVERY == 1:  # a sample: each is a CLI start
                at = [f["type"](bound)] if f["list"] else f["type"](bound)
                over = deep_merge(AT_BOUND_FIXUPS.get(dotted, {}), _overlay(f["path"], at))
                cases.append(Case(
                    f"bound: {dotted} = {at} (at {kind} {bound})", "config", "accept (config show prints it)",
                    setup=lambda ctx, over=over: ctx.saved.update(cfg=ctx.config(over)),
                    args=lambda ctx: ["config", "show", "-c", ctx.saved["cfg"]],
                    forbid=lambda ctx, res: [f"a value at its bound refused (exit {res.rc})"] if res.rc else [],
                    accept=lambda ctx, res: "accepted", klass=KLASSES[1]))
    return cases


def type_cases() -> list[Case]:
    """Class 1: wrong types (a numeric string, a boolean; a float in an int field; a list for a number) for
    every TYPE_EVERY-th number field (generated); ``config show``."""
    cases = []
    nums = [f for f in config_numbers() if not f["list"]]
    for i, f in enumerate(nums[::TYPE_EVERY]):
        dotted = ".".join(map(str, f["path"]))
        wrong: list[Any] = ["12", True] + ([2.5] if f["type"] is int else []) + ([[1, 2]] if i % 4 == 0 else [])
        for value in wrong:
            cases.append(Case(
                f"type: {dotted} = {value!r}", "config", f"refuse, naming {dotted}",
                words=re.escape(dotted).replace(r"\.0\.", r"(\.0\.|\[0\]\.?)"),
                setup=lambda ctx, over=_overlay(f["path"], value): ctx.saved.update(cfg=ctx.config(over)),
                args=lambda ctx: ["config", "show", "-c", ctx.saved["cfg"]], klass=KLASSES[2]))
    return cases


#: laid under the set-up of a case that must be refused before training: should it train anyway (a bug),
#: the one short round it runs keeps the fast set fast
QUICK: dict[str, Any] = {"federation": {"num_rounds": 1, "episodes_per_round": 1}}


def combo_cases() -> list[Case]:
    """Class 1: impossible combinations (the cross-field validators of config.py and the session checks
    that ``train`` runs before its first round), tried by ``train``."""
    k = KLASSES[3]
    dp, sa = {"dp": {"enabled": True}}, {"secagg": {"enabled": True}}
    combos: list[tuple[str, dict[str, Any], str]] = [
        ("sac.buffer_size 100 < learning_starts 500", {"sac": {"buffer_size": 100, "learning_starts": 500}},
         all_of(r"buffer_size", r"learning_starts")),
        ("sac.log_std_bounds low == high", {"sac": {"log_std_bounds": [1.0, 1.0]}}, r"log_std_bounds"),
        ("users.d2_mean above d2_bounds", {"users": {"d2_mean": 13.0}}, all_of(r"d2_mean", r"d2_bounds")),
        ("users.d2_mean below d2_bounds", {"users": {"d2_mean": 5.0}}, all_of(r"d2_mean", r"d2_bounds")),
        ("users.d2_bounds reversed", {"users": {"d2_bounds": [12.0, 6.0]}}, r"d2_bounds"),
        ("users.d2_bounds low 0", {"users": {"d2_bounds": [0.0, 12.0], "d2_mean": 6.0}}, r"d2_bounds"),
        ("users.initial_soc reversed", {"users": {"initial_soc": [0.9, 0.1]}}, r"initial_soc"),
        ("users.types duplicate names",
         {"users": {"types": [t | {"name": "standard"} for t in _default_types()[:2]]},
          "federation": {"agents": ["standard"]}}, r"unique|duplicate"),
        ("users.types.0.soc_departure above 1",
         {"users": {"types": [_default_types()[0] | {"soc_departure": [0.9, 1.2]}, *_default_types()[1:]]}},
         r"soc_departure"),
        ("federation.dp in local mode", {"federation": {**dp, "mode": "local"}}, r"dp needs mode 'federated'"),
        ("federation.dp in centralized mode", {"federation": {**dp, "mode": "centralized"}},
         r"dp needs mode 'federated'"),
        ("federation.dp with weighting samples",
         {"federation": {**dp, "weighting": "samples", "share_metrics": ["num-examples"]}},
         r"dp needs weighting 'equal'"),
        ("federation.secagg with weighting samples",
         {"fleet": {"size": 3}, "federation": {**sa, "weighting": "samples", "share_metrics": ["num-examples"]}},
         r"secagg needs weighting 'equal'"),
        ("federation.secagg in centralized mode", {"federation": {**sa, "mode": "centralized"}},
         r"secagg needs mode 'federated'"),
        ("federation.secagg with the 2 agents of the tiny run", {"federation": sa}, r"at least 3 clients"),
        ("federation.secagg, fraction_train 0.3 of 5 EVs",
         {"fleet": {"size": 5}, "federation": {**sa, "fraction_train": 0.3}}, r"at least 3 clients"),
        ("federation.dp.delta >= 1 / fleet size", {"federation": {"dp": {"enabled": True, "delta": 0.6}}},
         r"delta"),
        ("federation.min_train_nodes > min_available_nodes",
         {"federation": {"min_available_nodes": 1, "min_train_nodes": 2}},
         all_of(r"min_train_nodes", r"min_available_nodes")),
        ("federation.min_available_nodes > agents", {"federation": {"min_available_nodes": 5}},
         r"min_available_nodes"),
        ("federation.min_train_nodes > agents", {"federation": {"min_train_nodes": 3}}, r"min_train_nodes"),
        ("federation.weighting samples without num-examples shared", {"federation": {"weighting": "samples"}},
         r"num-examples"),
        ("federation.share_metrics reward_anxiety alone", {"federation": {"share_metrics": ["reward_anxiety"]}},
         r"reward_departure"),
        ("federation.share_metrics duplicate", {"federation": {"share_metrics": ["steps", "steps"]}},
         r"duplicate"),
        ("centralized mode with fleet variation",
         {"federation": {"mode": "centralized"}, "fleet": {"size": 2, "arrival_shift_std_h": 1.0}}, r"centralized"),
        ("the hybrid with fleet variation",
         {"hybrid": {"enabled": True}, "fleet": {"size": 2, "arrival_shift_std_h": 1.0}}, r"hybrid\.enabled"),
        ("observation.price_history_h 5 > prices.history_h 3",
         {"prices": {"history_h": 3}, "observation": {"price_history_h": 5}},
         all_of(r"price_history_h", r"prices\.history_h")),
        ("observation.price_history_h 24 > prices.history_h 23", {"observation": {"price_history_h": 24}},
         all_of(r"price_history_h", r"prices\.history_h")),
        ("fleet.charger_kw stronger than the battery", {"fleet": {"size": 2, "charger_kw": [10.0, 70.0]}},
         r"charger_kw"),
        ("fleet.charger_kw stronger than fleet.capacity_kwh",
         {"fleet": {"size": 2, "capacity_kwh": [20.0, 60.0], "charger_kw": [7.0, 22.0]}}, r"charger_kw"),
        ("fleet.capacity_kwh reversed", {"fleet": {"size": 2, "capacity_kwh": [60.0, 30.0]}}, r"capacity_kwh"),
        ("fleet.charger_kw low 0", {"fleet": {"size": 2, "charger_kw": [0.0, 7.0]}}, r"charger_kw"),
        ("prices.plausible_usd_per_mwh reversed", {"prices": {"plausible_usd_per_mwh": [100.0, -100.0]}},
         r"plausible_usd_per_mwh"),
        ("prices.source caiso without path", {"prices": {"source": "caiso"}}, r"prices\.path"),
        ("prices.path with source model", {"prices": {"path": "prices.csv"}}, all_of(r"prices\.path", r"source")),
        ("prices.day_ahead with source model", {"prices": {"day_ahead": {"demand_forecast_path": "d.csv"}}},
         r"day_ahead"),
        ("prices.day_ahead empty", {"prices": {"source": "caiso", "path": "p.csv", "day_ahead": {}}}, r"day_ahead"),
        ("prices.model_start not a date", {"prices": {"model_start": "2017-02-30"}}, r"model_start"),
        ("prices.region blank", {"prices": {"region": "  "}}, r"region"),
        ("sac.device cuda:x", {"sac": {"device": "cuda:x"}}, r"device"),
        ("users.min_session_h 47: longer than any window", {"users": {"min_session_h": 47}},
         all_of(r"no valid train session", r"min_session_h")),
        ("users.min_session_h 30 with prices.history_h 167", {"users": {"min_session_h": 30},
                                                              "prices": {"history_h": 167}},
         r"no valid (train|eval) session"),
        ("prices.model_days 20: no evaluation days", {"prices": {"model_days": 20}}, r"no valid eval session"),
        ("prices.model_days 2: too short for any session", {"prices": {"model_days": 2}},
         r"no valid (train|eval) session"),
        ("prices.train_last_day_of_month 30 with 30 model days", {"prices": {"model_days": 30,
                                                                              "train_last_day_of_month": 30}},
         r"no valid eval session"),
    ]
    return [Case(f"combo: {name}", "config", f"refuse before training, naming /{words}/", words=words,
                 setup=lambda ctx, over=over: ctx.saved.update(cfg=ctx.config(deep_merge(QUICK, over))),
                 args=lambda ctx: ["train", "--out", "run", "-c", ctx.saved["cfg"]],
                 forbid=lambda ctx, res: ["a training round ran"] if (ctx.dir / "run/rounds.csv").is_file() else [],
                 timeout=120, klass=k) for name, over, words in combos]


def _default_types() -> list[dict[str, Any]]:
    from fedcharge.config import default_user_types

    return [t.model_dump(mode="json") for t in default_user_types()]


# ---- class 2: damage to a price file
PRICE_DAYS = 60  # 2017-01-02 .. 2017-03-02: training days and evaluation days for `train`


def _good_series(n: int = 24 * PRICE_DAYS) -> list[tuple[str, str]]:
    times = _hours(n, "%Y-%m-%dT%H:%M:%S", utc_offset="-08:00")
    return [(t, f"{30 + 10 * ((h % 24) in range(16, 21)) + (h % 7):.2f}") for h, t in enumerate(times)]


def _rows_csv(rows: list[tuple[str, str]], header: str = "time,price_usd_per_mwh") -> str:
    return header + "\n" + "".join(f"{t},{p}\n" for t, p in rows)


def _set(rows: list[tuple[str, str]], i: int, price: str) -> list[tuple[str, str]]:
    return rows[:i] + [(rows[i][0], price)] + rows[i + 1:]


def _csv_damages() -> list[tuple[str, Callable[[], bytes], str]]:
    """(damage, the file's bytes, the words naming the problem) for the series CSV."""
    import random

    good = _good_series()
    text = _rows_csv(good)
    mid = 24 * 30 + 5  # an hour of a training day (2017-02-01 05:00)
    line = mid + 2
    swapped = good[:mid] + [good[mid + 1], good[mid]] + good[mid + 2:]
    return [
        ("empty file (0 bytes)", lambda: b"", r"empty|no (rows|data|prices|hours)|header"),
        ("truncated mid-line", lambda: text.encode()[: text.index("\n", len(text) // 2) + 14],
         r"line \d+|truncat|incomplete|missing|column|price"),
        ("random bytes", lambda: random.Random(0).randbytes(6000),
         r"utf|decode|encod|binary|not a (csv|text)|header|column"),
        ("UTF-16 encoded", lambda: text.encode("utf-16"), r"utf|decode|encod|header|column"),
        ("price column missing", lambda: "".join(f"{t}\n" for t, _ in [("time", "")] + good).encode(),
         r"price_usd_per_mwh"),  # the column a series CSV lacks, not the workbook's
        ("columns misnamed", lambda: _rows_csv(good, "timestamp,lmp").encode(), r"column|time|price_usd_per_mwh"),
        ("extra header rows", lambda: ("CAISO price report\nGenerated 2017-03-03\n" + text).encode(),
         r"header|column|line [123]\b|time"),
        ("duplicate hour", lambda: _rows_csv(good[:mid + 1] + [good[mid]] + good[mid + 1:]).encode(),
         r"duplicate|twice|repeated"),
        ("a gap of 2 hours", lambda: _rows_csv(good[:mid] + good[mid + 2:]).encode(), r"gap|missing"),
        ("hours out of order", lambda: _rows_csv(swapped).encode(),
         r"order|monoton|sort|backward|before|earlier|duplicate|gap"),
        ("naive times (no UTC offset)", lambda: _rows_csv([(t[:-6], p) for t, p in good]).encode(),
         r"offset|time ?zone|naive"),
        ("a NaN price", lambda: _rows_csv(_set(good, mid, "NaN")).encode(),
         all_of(rf"line {line}\b|2017-02-01|nan|finite|not a number", r"nan|finite|not a number|missing")),
        ("a text price", lambda: _rows_csv(_set(good, mid, "n/a")).encode(), r"n/a|not a number"),
        ("an empty price cell", lambda: _rows_csv(_set(good, mid, "")).encode(),
         r"empty|missing|not a number|line \d+"),
        ("a price of 1e12", lambda: _rows_csv(_set(good, mid, "1e12")).encode(), r"plausible"),
        ("a price of -1e12", lambda: _rows_csv(_set(good, mid, "-1e12")).encode(), r"plausible"),
    ]


def _price_file_case(name: str, klass: str, fname: str, make: Callable[[Ctx], None], words: str, cmd: str,
                     needs_caiso: bool = False) -> Case:
    named = re.escape(fname)
    def train_args(ctx: Ctx) -> list[Any]:
        return ["train", "--out", "run", "-c", ctx.config(deep_merge(QUICK, {"prices": {"source": "caiso",
                                                                                      "path": fname}}))]

    args: Any = train_args if cmd == "train" else ["prices", cmd, fname]
    return Case(f"{klass.split(': ')[1]}: {name} -> {cmd}", "price-file",
                f"refuse{' before training' if cmd == 'train' else ''}, naming {fname} and the problem",
                words=all_of(named, words), setup=make, args=args, timeout=180 if needs_caiso else 120,
                forbid=(lambda ctx, res: ["a training round ran"] if (ctx.dir / "run/rounds.csv").is_file() else [])
                if cmd == "train" else None, needs_caiso=needs_caiso, klass=klass)


def price_file_cases() -> list[Case]:
    """Class 2: each damage of the series CSV and of the CAISO workbook's bytes, through ``prices show``,
    ``prices fit`` and ``train`` (prices.source: caiso; refused before training)."""
    cases = []
    for dmg, make, words in _csv_damages():
        for cmd in ("show", "fit", "train"):
            cases.append(_price_file_case(dmg, KLASSES[4], "prices.csv",
                                          lambda ctx, make=make: ctx.write("prices.csv", make()), words, cmd))

    def workbook(how: str) -> Callable[[Ctx], None]:
        def setup(ctx: Ctx) -> None:
            if ctx.caiso is None:
                raise RuntimeError("the CAISO workbook is not available")
            data = ctx.caiso.read_bytes()
            out = {"empty": b"", "truncated": data[: len(data) // 2], "tail cut": data[: len(data) - 4096],
                   "bytes scrambled": data[:4096] + bytes(b ^ 0x5A for b in data[4096:8192]) + data[8192:]}[how]
            ctx.write("caiso_damaged.xlsx", out)

        return setup

    for how in ("empty", "truncated", "tail cut", "bytes scrambled"):
        for cmd in ("show", "fit", "train"):
            if how == "truncated" and cmd == "show":
                continue  # the earlier case "prices show: truncated workbook"
            cases.append(_price_file_case(f"workbook {how}", KLASSES[5], "caiso_damaged.xlsx", workbook(how),
                                          r"xlsx|workbook|zip|corrupt|read|empty", cmd, needs_caiso=True))
    return cases


# ---- class 3: every command's outputs onto its inputs
def stand_in_run(ctx: Ctx, name: str = "run") -> Path:
    """A run directory as files only (what ``report --no-compute`` and ``plot training`` read); run.json
    records the resolved config and its hash, as ``train`` records them."""
    from fedcharge.config import config_digest, load_config  # the recorded config, as train records it

    run = ctx.dir / name
    cfg = load_config(ctx.config(name=f"{name}/config.yaml"))
    (run / "run.json").write_text(json.dumps({"mode": "federated", "agents": ["standard", "early"],
                                              "num_rounds": 2, "status": "completed", "rounds_completed": 2,
                                              "config_sha256": config_digest(cfg),
                                              "config": cfg.model_dump(mode="json")}) + "\n")
    header = "round,agent,user_type,reward,reward_price,reward_anxiety,reward_departure,steps\n"
    (run / "metrics.csv").write_text(header + "".join(f"{r},{a},{t},-{r}.5,-1,-0.2,-0.3,100\n" for r in (1, 2)
                                                      for a, t in enumerate(("standard", "early"))))
    (run / "rounds.csv").write_text("round,wall_s,failures\n1,1.5,0\n2,1.4,0\n")
    ctx.write(f"{name}/checkpoints/policy.json", json.dumps({"obs_dim": 20, "actor_hidden": [32, 32]}) + "\n")
    ctx.write(f"{name}/checkpoints/global_latest.npz", b"PK\x03\x04 stand-in checkpoint bytes\n" * 4)
    remember(ctx, run)
    return run


def target_kept(rel: str) -> Callable[[Ctx, Result], list[str]]:
    """The file ``rel`` (its hash recorded at set-up) is still there, byte for byte."""
    def check(ctx: Ctx, _res: Result) -> list[str]:
        p = ctx.dir / rel
        if not p.is_file():
            return [f"{rel} gone"]
        return [] if hashlib.sha256(p.read_bytes()).hexdigest() == ctx.saved["target"] else [f"{rel} changed"]

    return check


def _record_target(rel: str) -> Callable[[Ctx], None]:
    return lambda ctx: ctx.saved.update(target=hashlib.sha256((ctx.dir / rel).read_bytes()).hexdigest())


def output_cases() -> list[Case]:
    """Class 3: each ``--out`` aimed at one of the command's inputs or at a record of the run (also with
    ``--overwrite``, also through a symbolic or a hard link): refused naming the path, the target's bytes
    unchanged."""
    k, cases = KLASSES[6], []
    refusal = r"input|record|refus|overwrite|own|same"

    def case(name: str, setup: Callable[[Ctx], None], args: list[str] | Callable[[Ctx], list[str]], named: str,
             keep: Callable[[Ctx, Result], list[str]]) -> Case:
        return Case(f"outputs: {name}", "outputs", f"refuse, naming {named}; the target unchanged",
                    words=all_of(re.escape(named), refusal), setup=setup, args=args, keep=keep, klass=k)

    for rel in ("run.json", "config.yaml", "metrics.csv", "rounds.csv", "checkpoints/policy.json",
                "checkpoints/global_latest.npz"):
        for extra in ([], ["--overwrite"]):
            tag = " --overwrite" if extra else ""
            cases.append(case(f"report run --out run/{rel}{tag}", stand_in_run,
                              ["report", "run", "--no-compute", "--out", f"run/{rel}", *extra], rel, unchanged))
    for cmd, other in ((["report", "run", "--no-compute"], "training.png"),
                       (["plot", "training", "run"], "report.html")):
        def with_record(ctx: Ctx, other: str = other) -> None:  # another command's record: fedcharge's own mark
            run = stand_in_run(ctx)
            src = _png() if other.endswith(".png") else b"<!doctype html><!-- fedcharge report --><html></html>\n"
            (run / other).write_bytes(src)
            _record_target(f"run/{other}")(ctx)

        label = "plot training" if cmd[0] == "plot" else "report"
        cases.append(case(f"{label} run --out run/{other} --overwrite (another command's record)",
                          with_record, [*cmd, "--out", f"run/{other}", "--overwrite"], other,
                          both(unchanged, target_kept(f"run/{other}"))))
    cases.append(case("report run -c cfg.yaml --out cfg.yaml --overwrite",
                      lambda ctx: (stand_in_run(ctx), ctx.config(), _record_target("cfg.yaml")(ctx)),
                      ["report", "run", "--no-compute", "-c", "cfg.yaml", "--out", "cfg.yaml", "--overwrite"],
                      "cfg.yaml", both(unchanged, target_kept("cfg.yaml"))))
    for rel in ("metrics.csv", "run.json", "rounds.csv"):
        for extra in ([], ["--overwrite"]):
            tag = " --overwrite" if extra else ""
            cases.append(case(f"plot training run --out run/{rel}{tag}", stand_in_run,
                              ["plot", "training", "run", "--out", f"run/{rel}", *extra], rel, unchanged))

    def cfg_and_links(ctx: Ctx) -> None:
        ctx.config()
        (ctx.dir / "cfg_link.yaml").symlink_to("cfg.yaml")
        os.link(ctx.dir / "cfg.yaml", ctx.dir / "cfg_hard.yaml")
        _record_target("cfg.yaml")(ctx)

    for out, extra in (("cfg.yaml", []), ("cfg.yaml", ["--overwrite"]), ("cfg_link.yaml", ["--overwrite"]),
                       ("cfg_hard.yaml", ["--overwrite"]), ("./sub/../cfg.yaml", ["--overwrite"])):
        tag = " --overwrite" if extra else ""
        named = "cfg_link.yaml|cfg.yaml" if "link" in out else ("cfg_hard.yaml|cfg.yaml" if "hard" in out
                                                                else "cfg.yaml")
        cases.append(Case(f"outputs: plot trips -c cfg.yaml --out {out}{tag}", "outputs",
                          "refuse, naming the path; the config unchanged", words=all_of(named, refusal),
                          setup=lambda ctx: (cfg_and_links(ctx), (ctx.dir / "sub").mkdir()),
                          args=["plot", "trips", "-c", "cfg.yaml", "--out", out, *extra],
                          keep=target_kept("cfg.yaml"), klass=k))

    def prices_and_links(ctx: Ctx) -> None:
        ctx.write("prices.csv", _rows_csv(_good_series()))
        (ctx.dir / "prices_link.csv").symlink_to("prices.csv")
        os.link(ctx.dir / "prices.csv", ctx.dir / "prices_hard.csv")
        _record_target("prices.csv")(ctx)

    for out, extra in (("prices.csv", []), ("prices.csv", ["--overwrite"]), ("prices_link.csv", ["--overwrite"]),
                       ("prices_hard.csv", ["--overwrite"])):
        tag = " --overwrite" if extra else ""
        cases.append(Case(f"outputs: prices fit prices.csv --out {out}{tag}", "outputs",
                          "refuse, naming the path; the price file unchanged",
                          words=all_of(re.escape(out) + "|prices\\.csv", refusal), setup=prices_and_links,
                          args=["prices", "fit", "prices.csv", "--out", out, *extra],
                          keep=target_kept("prices.csv"), klass=k))
    cases.append(Case("outputs: prices fit --out a record of a run (run/run.json) --overwrite", "outputs",
                      "refuse, naming run.json; the run unchanged", words=all_of(r"run\.json", refusal),
                      setup=lambda ctx: (stand_in_run(ctx), ctx.write("prices.csv", _rows_csv(_good_series()))),
                      args=["prices", "fit", "prices.csv", "--out", "run/run.json", "--overwrite"],
                      keep=unchanged, klass=k))
    cases.append(Case("outputs: plot trips --out a folder (run/)", "outputs",
                      "refuse, naming the folder; the run unchanged", words=all_of(r"run", r"folder|director"),
                      setup=stand_in_run, args=["plot", "trips", "--out", "run"], keep=unchanged, klass=k))
    return cases


# ---- class 5: each file of a run directory missing, truncated or garbled, for each command that reads it
DAMAGES = ("missing", "truncated", "garbled")
FINAL_CHECKPOINT = f"checkpoints/global_round_{TINY['federation']['num_rounds']:04d}.npz"


def damage(path: Path, how: str) -> None:
    """``missing``: deleted; ``truncated``: its first half kept; ``garbled``: every byte XOR 0x5A (same size)."""
    if how == "missing":
        path.unlink()
    elif how == "truncated":
        truncate(path, 0.5)
    else:
        path.write_bytes(bytes(b ^ 0x5A for b in path.read_bytes()))


def damage_run_file(ctx: Ctx, run: Path, rel: str, how: str) -> None:
    """:func:`damage` ``run/rel``; ``ctx.saved["damaged"]``: the run's files that are that file (a hard link,
    such as global_latest.npz of the final round's checkpoint, is the same file), exempt from the
    records-kept checks."""
    inode = (run / rel).stat().st_ino
    ctx.saved["damaged"] = {p.relative_to(run).as_posix() for p in run.rglob("*")
                            if p.is_file() and p.stat().st_ino == inode}
    damage(run / rel, how)


def checkpoint_run(ctx: Ctx, name: str = "run") -> Path:
    """A run directory as ``train`` leaves a completed 2-round run, written without a training round: the
    records of :func:`stand_in_run`, run.json with the resolved config and its hash, and the untrained global
    model of the tiny config as each round's checkpoint (what evaluate, simulate-week and report read)."""
    # fedcharge's own API writes the checkpoints (jax: loaded by the cases that need it only)
    from fedcharge.agent_setup import RunResources
    from fedcharge.config import load_config
    from fedcharge.rundir import RunDir

    run = stand_in_run(ctx, name)
    agent = RunResources(load_config(run / "config.yaml")).new_agent(seed=0)
    rd = RunDir(run)
    for r in range(TINY["federation"]["num_rounds"] + 1):
        rd.save_global(r, agent.get_weights(), agent.dims())
    remember(ctx, run)
    return run


def evaluated_run(ctx: Ctx) -> Path:
    """:func:`checkpoint_run`, evaluated (``evaluate``, in this case's own way of running commands)."""
    run = checkpoint_run(ctx)
    res = ctx.cli(["evaluate", "run", "--controllers", "uncontrolled,policy"], timeout=180)
    if res.rc != 0:
        raise RuntimeError(f"evaluate of the stand-in run failed: {first_line(res)}")
    remember(ctx, run)
    return run


#: command -> (its arguments, the run files it reads, the run it reads them from)
RUN_READERS: dict[str, tuple[list[str], tuple[str, ...], Callable[[Ctx], Path]]] = {
    "evaluate": (["evaluate", "run", "--controllers", "uncontrolled,policy"],
                 ("run.json", "config.yaml", "checkpoints/policy.json", FINAL_CHECKPOINT), checkpoint_run),
    "simulate-week": (["simulate-week", "run"], ("run.json", "config.yaml", "checkpoints/policy.json",
                                                 FINAL_CHECKPOINT), checkpoint_run),
    "report --no-compute": (["report", "run", "--no-compute"], ("run.json", "config.yaml", "metrics.csv"),
                            stand_in_run),
    "report --no-compute (evaluated)": (["report", "run", "--no-compute"], ("evaluation.csv", "evaluation.json"),
                                        evaluated_run),
    "plot training": (["plot", "training", "run"], ("metrics.csv",), stand_in_run),
}


def others_kept(ctx: Ctx, _res: Result | None = None) -> list[str]:
    """Every record of the run but the damaged file still there, byte for byte."""
    run, before, hit = ctx.saved["run"], ctx.saved["hashes"], ctx.saved["damaged"]
    now = file_hashes(run)
    bad = [k for k in before if k not in hit and now.get(k) != before[k]]
    return [f"changed or gone: {', '.join(bad[:4])}"] if bad else []


def names_it(rel: str) -> Callable[[Ctx, Result], str | None]:
    """Exit 0 is right only where the command went on saying the file is missing or damaged."""
    name = Path(rel).name
    return lambda ctx, res: f"went on, naming {name}" if name in res.text else None


#: the run files ``train --resume`` reads (class 5 on the shared tiny run: these cases train)
RESUME_READS = ("run.json", "config.yaml", "metrics.csv", "rounds.csv", FINAL_CHECKPOINT,
                f"state/agent_0_r{TINY['federation']['num_rounds']:04d}.npz")


def resume_kept(ctx: Ctx, res: Result) -> list[str]:
    """A refused --resume touched nothing but the damaged file; one that went on kept every earlier row of
    the tables it did not find damaged (up to the round it says it continued after)."""
    if res.rc != 0:
        return others_kept(ctx, res)
    hit = ctx.saved["damaged"]
    for name in ("metrics", "rounds"):
        if f"{name}.csv" in hit:
            ctx.saved[name] = []  # the damaged table itself: its rows are not the resume's to keep
    return rows_kept_to_fallback(ctx, res)


def resume_cases() -> list[Case]:
    """Class 5 for ``train --resume``: each file it reads, missing / truncated / garbled, on a copy of the
    shared tiny run: refused naming the file, or resumed to round 3 saying which file it did without."""
    k, cases = KLASSES[8], []
    rounds = TINY["federation"]["num_rounds"] + 1
    for rel in RESUME_READS:
        for how in DAMAGES:
            def setup(ctx: Ctx, rel: str = rel, how: str = how) -> None:
                run = ctx.run_copy()
                remember(ctx, run)
                damage_run_file(ctx, run, rel, how)

            name = Path(rel).name
            cases.append(Case(f"run file: train --resume, {rel} {how}", "run-file",
                              f"refuse naming {name}, or resume to round {rounds} naming it; rows kept",
                              args=["train", "--resume", "run", "--rounds", str(rounds)], words=re.escape(name),
                              setup=setup, keep=resume_kept,
                              accept=lambda ctx, res, name=name: (f"resumed, naming {name}" if name in res.text
                                                                  and resumed_ok(rounds)(ctx, res) else None),
                              needs_run=True, timeout=240, klass=k))
    return cases


def run_file_cases() -> list[Case]:
    """Class 5: each file a command reads, missing / truncated / garbled: refused with a line naming the
    file, or gone on saying so; the run's other records unchanged. On a run written without training
    (:func:`checkpoint_run`, :func:`stand_in_run`): these need no training round."""
    k, cases = KLASSES[8], []
    for cmd, (args, files, make_run) in RUN_READERS.items():
        for rel in files:
            for how in DAMAGES:
                def setup(ctx: Ctx, rel: str = rel, how: str = how, make_run: Callable[[Ctx], Path] = make_run) -> None:
                    damage_run_file(ctx, make_run(ctx), rel, how)

                name = Path(rel).name
                cases.append(Case(f"run file: {cmd}, {rel} {how}", "run-file",
                                  f"refuse naming {name}, or go on naming it; the other records unchanged",
                                  args=args, words=re.escape(name), setup=setup, keep=others_kept,
                                  accept=names_it(rel), timeout=180, klass=k))
    return cases


# ---- class 4: the env API (python -c)
ENV_OK = "{'prices': {'model_days': 45, 'train_synthetic_days': 0}}"


def env_api_cases() -> list[Case]:
    """Class 4: ``gymnasium.make("fedcharge/EVCharging-v0", ...)`` and ``step`` on bad arguments: a
    ValueError / ConfigError naming the problem (:func:`classify_py`)."""
    k = KLASSES[7]
    pre = "import gymnasium, fedcharge; "
    make = pre + "env = gymnasium.make('fedcharge/EVCharging-v0', config={cfg}{kw}); "
    stepping = make.format(cfg=ENV_OK, kw="") + "env.reset(seed=0); env.step(ACTION)"
    specs: list[tuple[str, str, str]] = [
        ("make: config sac.gamma 2", make.format(cfg="{'sac': {'gamma': 2.0}}", kw=""), r"sac\.gamma"),
        ("make: config unknown key", make.format(cfg="{'sac': {'batchsize': 16}}", kw=""), r"batchsize"),
        ("make: config reward.sigma_p 'big'", make.format(cfg="{'reward': {'sigma_p': 'big'}}", kw=""),
         r"sigma_p"),
        ("make: config a missing YAML file", make.format(cfg="'nosuch.yaml'", kw=""), r"nosuch\.yaml"),
        ("make: config=5", make.format(cfg="5", kw=""), r"config"),
        ("make: config users.d2_mean outside d2_bounds", make.format(cfg="{'users': {'d2_mean': 20.0}}", kw=""),
         r"d2_mean"),
        ("make: user_type nosuch", make.format(cfg=ENV_OK, kw=", user_type='nosuch'"), r"nosuch"),
        ("make: split nosuch", make.format(cfg=ENV_OK, kw=", split='nosuch'"), r"split|nosuch"),
        ("make: render_mode human", make.format(cfg=ENV_OK, kw=", render_mode='human'"), r"render_mode|human"),
        ("make: render_mode nosuch", make.format(cfg=ENV_OK, kw=", render_mode='nosuch'"), r"render_mode|nosuch"),
        ("step(None)", stepping.replace("ACTION", "None"), r"action|None"),
        ("step('x')", stepping.replace("ACTION", "'x'"), r"action|'x'"),
        ("step([1, 2])", stepping.replace("ACTION", "[1, 2]"), r"action|shape|2"),
        ("step(float('nan'))", stepping.replace("ACTION", "float('nan')"), r"action|nan|finite"),
        ("step([[0.1]] * 3)", stepping.replace("ACTION", "[[0.1]] * 3"), r"action|shape"),
    ]
    return [Case(f"env API: {name}", "env-api", f"a one-line ValueError/ConfigError naming /{words}/",
                 words=words, code=code, timeout=120, klass=k) for name, code, words in specs]


# ---- class 6: SIGINT, SIGTERM and SIGKILL at each stage, then resume, evaluate and report
#: rounds of the run a signal case trains (the stages below need three)
SIGNAL_ROUNDS = 3


def send(p: subprocess.Popen[bytes], sig: signal.Signals) -> None:
    """SIGINT as Ctrl-C sends it (the terminal's whole foreground group), SIGKILL as ``kill -9`` of a job
    (every process of it: one killed alone cannot clean up, by definition), SIGTERM to the main process
    (``kill``, a job scheduler's notice)."""
    if sig == signal.SIGTERM:
        os.kill(p.pid, sig)
    else:
        os.killpg(p.pid, sig)


def start_cli(ctx: Ctx, args: list[str], log_name: str) -> tuple[subprocess.Popen[bytes], Any]:
    log = (ctx.dir / log_name).open("wb")
    p = subprocess.Popen([sys.executable, "-m", "fedcharge.cli", *map(str, args)], cwd=ctx.dir, env=ctx.env,
                         stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
    return p, log


def wait_until(p: subprocess.Popen[bytes], cond: Callable[[], bool], limit: float) -> bool:
    """Poll ``cond`` every 0.1 s while ``p`` runs; True once it holds (False: ``p`` ended or ``limit`` passed)."""
    t0 = time.time()
    while time.time() - t0 < limit and p.poll() is None:
        if cond():
            return True
        time.sleep(0.1)
    return False


def interrupt(ctx: Ctx, p: subprocess.Popen[bytes], log: Any, sig: signal.Signals) -> tuple[str | None, list[str]]:
    """Send ``sig`` to ``p``; wait for it to go (20 s) and for its processes to go (2 s more). Returns
    (a hang message or None, notes)."""
    kids = descendants(p.pid)
    send(p, sig)
    t_sig = time.time()
    try:
        try:
            rc = p.wait(20)
        except subprocess.TimeoutExpired:
            return f"not gone 20 s after {sig.name}", []
        exit_s = time.time() - t_sig
        time.sleep(2)
        left = alive(kids, p.pid)
    finally:
        if p.poll() is None:
            kill_group(p.pid)
            p.wait()
        log.close()
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    notes = [f"{sig.name}: rc {rc} after {exit_s:.1f} s"]
    if left:
        names = Counter(left.values())
        return f"{len(left)} processes left ({', '.join(f'{n}x{k}' for k, n in names.items())})", notes
    return None, notes


def interrupted_output(ctx: Ctx, log_name: str, sig: signal.Signals, rc_expected: bool = True) -> str | None:
    """What a signalled command printed: a traceback (or, for SIGINT/SIGTERM, no word on the interruption)
    is a finding; SIGKILL leaves no word to check."""
    out = (ctx.dir / log_name).read_text(errors="replace")
    if TRACEBACK in out:
        return "traceback: the interrupted command printed one"
    if sig != signal.SIGKILL and rc_expected and not re.search(r"interrupt|resume|abort", out, re.I):
        return "silent: no word on the interruption"
    return None


def evaluation_problem_of(run: Path) -> str | None:
    # fedcharge's own check of a run's evaluation files (evaluation.json's digests, its checkpoints)
    from fedcharge.evaluation.runs import evaluation_problem

    return evaluation_problem(run)


def then_resume_evaluate_report(ctx: Ctx, run: Path, rounds: int) -> list[str]:
    """After an interruption: ``train --resume`` completes the run, then ``evaluate`` and ``report`` run on
    it; problems found (each a line)."""
    problems = []
    res = ctx.cli(["train", "--resume", "run", "--rounds", str(rounds)], timeout=300)
    info = run_info(run)
    if res.timed_out or res.rc != 0 or info.get("status") != "completed" or info.get("rounds_completed") != rounds:
        problems.append(f"--resume: rc {res.rc}, status {info.get('status')!r}, rounds {info.get('rounds_completed')}"
                        f": {first_line(res)}")
    for args in (["evaluate", "run", "--controllers", "uncontrolled,policy"], ["report", "run"]):
        res = ctx.cli(args, timeout=300)
        if res.rc != 0 or TRACEBACK in res.out:
            problems.append(f"{args[0]} afterwards: rc {res.rc}: {first_line(res)}")
    if not problems and (why := evaluation_problem_of(run)):
        problems.append(f"after evaluate: {why}")
    return problems


TRAIN_STAGES: dict[str, Callable[[Path], bool]] = {
    # pre-checks, imports, Flower and Ray starting: run.json is written, no round has ended
    "starting": lambda run: (run / "run.json").is_file(),
    # round 1 recorded, round 2 running
    "mid-run": lambda run: len(csv_rows(run / "rounds.csv")) >= 2,
    # every round but the last recorded: the last round, then the final records
    "last round": lambda run: len(csv_rows(run / "rounds.csv")) >= SIGNAL_ROUNDS,
}


def train_signal_runner(sig: signal.Signals, stage: str) -> Callable[[Ctx], tuple[str, str]]:
    """``train`` of a 3-round run, ``sig`` at ``stage``: gone within 20 s with its processes, no traceback,
    a word on it (not SIGKILL); then --resume completes the run, the earlier rounds' rows kept, and evaluate
    and report work."""
    def run(ctx: Ctx) -> tuple[str, str]:
        cfg = ctx.config({"federation": {"num_rounds": SIGNAL_ROUNDS}})
        run_dir = ctx.dir / "run"
        p, log = start_cli(ctx, ["train", "--out", "run", "-c", cfg], "train.log")
        if not wait_until(p, lambda: TRAIN_STAGES[stage](run_dir), 240):
            if p.poll() is None:
                kill_group(p.pid)
            p.wait()
            log.close()
            return "error", f"train ended (rc {p.returncode}) or took too long before stage {stage!r}"
        remember(ctx, run_dir)
        hang, notes = interrupt(ctx, p, log, sig)
        if hang:
            return "hang", f"{hang}; " + "; ".join(notes)
        info = run_info(run_dir)
        notes.append(f"run.json status {info.get('status')!r}, {info.get('rounds_completed')} rounds")
        done = int(info.get("rounds_completed", 0) or 0)
        for name in ("metrics", "rounds"):  # rows of a round cut short may be redone
            rows = ctx.saved[name]
            ctx.saved[name] = rows[:1] + [r for r in rows[1:] if r and r[0].isdigit() and int(r[0]) <= done]
        lost = rows_kept(ctx)
        if sig != signal.SIGKILL and info.get("status") == "running":
            lost.append("run.json says 'running' after the process ended")
        finding = interrupted_output(ctx, "train.log", sig)
        lost += then_resume_evaluate_report(ctx, run_dir, SIGNAL_ROUNDS)
        lost += rows_kept(ctx)
        if lost:
            return "lost", "; ".join(lost + notes)[:300]
        if finding:
            return finding.split(":")[0], finding + "; " + "; ".join(notes)
        return "clear", "; ".join(notes) + f"; resumed to round {SIGNAL_ROUNDS}, evaluated, reported"

    return run


def command_signal_runner(sig: signal.Signals, args: list[str], after_s: float) -> Callable[[Ctx], tuple[str, str]]:
    """``args`` on a copy of the tiny run, ``sig`` ``after_s`` seconds in (while it evaluates / simulates):
    gone within 20 s, no traceback, the run's records unchanged, no half-written evaluation; the same
    command run again, then evaluate and report, work."""
    def run(ctx: Ctx) -> tuple[str, str]:
        run_dir = ctx.run_copy()
        remember(ctx, run_dir)
        p, log = start_cli(ctx, args, "cmd.log")
        if wait_until(p, lambda: False, after_s) or p.poll() is not None:
            log.close()
            return "error", f"{args[0]} ended (rc {p.returncode}) before the signal at {after_s} s"
        hang, notes = interrupt(ctx, p, log, sig)
        if hang:
            return "hang", f"{hang}; " + "; ".join(notes)
        lost = unchanged(ctx)
        why = evaluation_problem_of(run_dir)
        if why and "is missing" not in why:
            lost.append(f"evaluation files after the signal: {why}")
        finding = interrupted_output(ctx, "cmd.log", sig, rc_expected=False)
        for again in (args, ["evaluate", "run", "--controllers", "uncontrolled,policy"], ["report", "run"]):
            res = ctx.cli(again, timeout=300)
            if res.rc != 0 or TRACEBACK in res.out:
                lost.append(f"{' '.join(again[:2])} afterwards: rc {res.rc}: {first_line(res)}")
        if not lost and (why := evaluation_problem_of(run_dir)):
            lost.append(f"after evaluate: {why}")
        if lost:
            return "lost", "; ".join(lost + notes)[:300]
        if finding:
            return finding.split(":")[0], finding + "; " + "; ".join(notes)
        return "clear", "; ".join(notes) + "; run again, evaluated, reported"

    return run


def signal_cases() -> list[Case]:
    """Class 6: each signal at each stage of ``train``, and during ``evaluate`` and ``report``."""
    k, cases = KLASSES[9], []
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        for stage in TRAIN_STAGES:
            cases.append(Case(f"signal: {sig.name} during train ({stage}), then resume, evaluate, report", "signal",
                              "gone <= 20 s with its processes; --resume completes; evaluate + report work",
                              runner=train_signal_runner(sig, stage), klass=k))
        for args, after in ((["evaluate", "run", "--controllers", "uncontrolled,mpc,optimal,policy"], 3.0),
                            (["report", "run"], 5.0)):
            cases.append(Case(f"signal: {sig.name} during {args[0]}, then {args[0]} again, evaluate, report",
                              "signal", "gone <= 20 s; records unchanged, no half-written evaluation; runs again",
                              runner=command_signal_runner(sig, args, after), needs_run=True, klass=k))
    return cases


# ---- class 7: two commands at once on one run directory
def concurrent_runner(a: list[str], b: list[str], fresh: bool = False,
                      one_must_refuse: bool = False) -> Callable[[Ctx], tuple[str, str]]:
    """``a``, then ``b`` once ``a`` holds the run directory (its lock, or 1.5 s), on a copy of the tiny run
    (``fresh``: on a new directory): each ends with exit 0 or a one-line refusal saying the directory is
    busy; at least one succeeds (``one_must_refuse``: exactly one); the run's records intact afterwards
    (rows kept, evaluation files consistent) and evaluate works on it."""
    def run(ctx: Ctx) -> tuple[str, str]:
        cfg = ctx.config()
        run_dir = ctx.dir / "run"
        if not fresh:
            ctx.run_copy()
            remember(ctx, run_dir)
        subst = {"CFG": str(cfg)}
        pa, la = start_cli(ctx, [subst.get(x, x) for x in a], "a.log")
        wait_until(pa, lambda: (run_dir / ".lock").is_file() or (run_dir / "run.lock").is_file(), 1.5)
        pb, lb = start_cli(ctx, [subst.get(x, x) for x in b], "b.log")
        rcs = []
        for p, log in ((pa, la), (pb, lb)):
            try:
                rcs.append(p.wait(400))
            except subprocess.TimeoutExpired:
                kill_group(p.pid)
                p.wait()
                rcs.append(None)
            finally:
                log.close()
        outs = [(ctx.dir / n).read_text(errors="replace") for n in ("a.log", "b.log")]
        if None in rcs:
            return "hang", f"rc {rcs}"
        if any(TRACEBACK in o for o in outs):
            which = "a" if TRACEBACK in outs[0] else "b"
            return "traceback", f"{which}: " + first_line(Result(1, outs[0 if which == 'a' else 1], 0))
        ok = [rc == 0 for rc in rcs]
        busy = r"being trained|busy|lock|in use|running|another"
        unclear = [i for i, (good, o) in enumerate(zip(ok, outs)) if not good
                   and not re.search(busy, re.sub(r"\s+", " ", o), re.I)]
        problems = []
        if not fresh:
            problems += rows_kept(ctx)
        if not any(ok):
            problems.append(f"neither succeeded: rc {rcs}")
        why = evaluation_problem_of(run_dir) if (run_dir / "evaluation.json").is_file() else None
        if why:
            problems.append(f"evaluation files: {why}")
        res = ctx.cli(["evaluate", "run", "--controllers", "uncontrolled,policy"], timeout=300)
        if res.rc != 0:
            problems.append(f"evaluate afterwards: rc {res.rc}: {first_line(res)}")
        if problems:
            return "lost", "; ".join(problems)[:300]
        if one_must_refuse and all(ok):
            return "silent", "both succeeded where one should have been refused"
        if unclear:
            return "silent", f"{'ab'[unclear[0]]} failed (rc {rcs[unclear[0]]}) without saying why: " + \
                first_line(Result(1, outs[unclear[0]], 0))
        return ("clear" if not all(ok) else "ok"), f"rc {rcs}"

    return run


def concurrency_cases() -> list[Case]:
    """Class 7: two commands at once on one run directory."""
    k = KLASSES[10]
    resume = ["train", "--resume", "run", "--rounds", "3"]
    ev = ["evaluate", "run", "--controllers", "uncontrolled,policy"]
    specs: list[tuple[str, list[str], list[str], bool, bool]] = [
        ("train --out run twice (a new directory)", ["train", "--out", "run", "-c", "CFG"],
         ["train", "--out", "run", "-c", "CFG"], True, True),
        ("train --resume twice", resume, resume, False, True),
        ("train --resume + evaluate", resume, ev, False, True),
        ("train --resume + report", resume, ["report", "run"], False, True),
        ("train --resume + simulate-week", resume, ["simulate-week", "run"], False, True),
        ("evaluate twice", ev, ev, False, False),
        ("evaluate + report", ev, ["report", "run"], False, False),
    ]
    return [Case(f"concurrent: {name}", "concurrent",
                 "each exit 0 or refused as busy" + ("; exactly one runs" if one else "") + "; the run intact",
                 runner=concurrent_runner(a, b, fresh, one), needs_run=not fresh, klass=k)
            for name, a, b, fresh, one in specs]


def cases_by_class() -> list[Case]:
    """The cases written from the classes of bad input (:data:`KLASSES`)."""
    return (bound_cases() + type_cases() + combo_cases() + price_file_cases() + output_cases() + env_api_cases()
            + run_file_cases() + resume_cases() + signal_cases() + concurrency_cases())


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
             env: dict[str, str], in_process: bool = False) -> dict[str, Any]:
    """Set ``case`` up in ``root/case<i>`` and run it; ``in_process``: the command in this process (a fast
    case only, run one at a time; the process's environment must be ``env``: ``main`` sees to both)."""
    if in_process and not case.fast:
        raise ValueError(f"{case.name}: only a fast case runs in-process")
    d = root / f"case{i:02d}"
    d.mkdir()
    ctx = Ctx(d, base_run, caiso, env, in_process=in_process)
    t0 = time.time()
    try:
        if case.runner is not None:
            outcome, msg = case.runner(ctx)
        else:
            if case.setup:
                case.setup(ctx)
            if case.code:
                res = run_py_in_process(case.code, d) if in_process else run_py(case.code, d, env, case.timeout)
            else:
                args = case.args(ctx) if callable(case.args) else case.args
                res = ctx.cli([str(a) for a in args], timeout=case.timeout)
            (d / "output.txt").write_text(res.out)
            outcome, msg = classify(case, ctx, res)
    except Exception as exc:  # the benchmark's own failure: never stops the other cases
        outcome, msg = "error", f"{type(exc).__name__}: {exc}"
    if ctx.notes:
        msg = f"{msg} [{'; '.join(ctx.notes)}]"
    return {"case": case.name, "group": case.group, "klass": case.klass, "expected": case.expected, "outcome": outcome,
            "message": msg, "wall_s": round(time.time() - t0, 1), "dir": str(d)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", help="run only the cases whose name or group contains this (case-insensitive)")
    ap.add_argument("--fast", action="store_true", help="run only the fast cases (tests/test_bad_inputs.py's)")
    ap.add_argument("--slow", action="store_true", help="run only the cases that need a training round")
    ap.add_argument("--keep", type=Path, help="keep every case's folder under this directory")
    ap.add_argument("--json", type=Path, help="write the outcomes as JSON")
    ap.add_argument("--jobs", type=int, default=2, help="cases run side by side (the signal cases run alone)")
    ap.add_argument("--in-process", action="store_true",
                    help="run the fast cases' commands inside this process, one after another (no interpreter "
                         "start per case; tests/test_bad_inputs.py runs every fast case so)")
    ap.add_argument("--shard", default="0/1", help="K/N: run only every N-th case from the K-th (0-based)")
    ap.add_argument("--names", type=Path, help="run only the cases named in this file (one name a line)")
    opts = ap.parse_args()
    try:
        shard, n_shards = map(int, opts.shard.split("/"))
        if not 0 <= shard < n_shards:
            raise ValueError
    except ValueError:
        ap.error(f"--shard {opts.shard!r}: expected K/N with 0 <= K < N")

    from rich.console import Console
    from rich.table import Table

    console = Console(width=None if sys.stdout.isatty() else 200)
    cases = fast_cases() if opts.fast or opts.in_process else build_cases()
    if opts.slow:
        cases = [c for c in cases if not c.fast]
    if opts.only:
        cases = [c for c in cases if opts.only.lower() in f"{c.name} {c.group} {c.klass}".lower()]
    if opts.names:
        wanted = set(opts.names.read_text().splitlines())
        cases = [c for c in cases if c.name in wanted]
    cases = cases[shard::n_shards]
    if opts.keep:
        opts.keep.mkdir(parents=True, exist_ok=True)
        root = Path(tempfile.mkdtemp(prefix="bad_inputs-", dir=opts.keep))
    else:
        root = Path(tempfile.mkdtemp(prefix="fcbad-"))
    cache = root / "cache"
    cache.mkdir()
    env = cli_env(cache)
    if opts.in_process:
        os.environ.clear()
        os.environ.update(env)
        opts.jobs = 1  # one working directory per process
    caiso = find_caiso()
    t0 = time.time()
    results: list[dict[str, Any]] = []
    wall = 0.0
    try:
        needs_run = any(c.needs_run for c in cases)
        base_run, note = make_base_run(root, env) if needs_run else (None, "not needed")
        console.print(f"[dim]{len(cases)} cases; shared tiny run: {note}; CAISO workbook: {caiso or 'not found'}[/]")
        done = 0

        def one(i: int) -> dict[str, Any]:
            nonlocal done
            r = run_case(cases[i], root, i, base_run, caiso, env, in_process=opts.in_process)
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
    console.print(class_table(results))
    if opts.keep:
        console.print(f"case folders kept in {root}")
    if opts.json:
        opts.json.parent.mkdir(parents=True, exist_ok=True)
        opts.json.write_text(json.dumps({"wall_s": round(wall, 1), "counts": {o: counts.get(o, 0) for o in OUTCOMES},
                                         "cases": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
