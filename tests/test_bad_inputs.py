"""Every fast case of benchmarks/bad_inputs.py (those that need no training round) as a test.

Each case sets up a bad input in a folder of its own, runs one ``fedcharge`` command on it and is
classified by the benchmark (ok / clear / traceback / silent / lost / hang / error); a case passes
where its outcome is in ``PASSING`` (ok: handled correctly, clear: refused naming the problem).

All of them run with ``--in-process``: the benchmark's own process runs each command through typer's
``CliRunner`` (the ``fedcharge`` app as ``python -m fedcharge.cli`` runs it, without an interpreter
start per case), in two such processes side by side. A sample of them (:data:`SUBPROCESS_EVERY`) also
runs as a real ``python -m fedcharge.cli`` subprocess each, and must end the same way both times. The
cases on the real CAISO workbook skip where it is absent (fail under FEDCHARGE_REQUIRE_DATA=1, as the
``caiso_xlsx`` fixture does).
"""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

pytestmark = pytest.mark.slow  # ~440 cases: about a minute on two cores

REPO = Path(__file__).resolve().parents[1]
BENCHMARK = REPO / "benchmarks" / "bad_inputs.py"


def _load_benchmark() -> ModuleType:
    spec = importlib.util.spec_from_file_location("fedcharge_benchmark_bad_inputs", BENCHMARK)
    assert spec is not None and spec.loader is not None, BENCHMARK
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


bad_inputs = _load_benchmark()
CASES = bad_inputs.fast_cases()
#: every this-many-th fast case also runs as a subprocess of its own (the real command line)
SUBPROCESS_EVERY = 20
SUBPROCESS = {c.name for c in CASES[::SUBPROCESS_EVERY]}
#: the in-process shards (each a process of its own, running its cases one after another)
SHARDS = 2

#: fast cases that fail today, by name -> why (strict: a fix makes them fail until taken off here)
KNOWN_FAILURES: dict[str, str] = {}


def _case_id(name: str) -> str:
    return re.sub(r"[^\w.+-]+", "-", name).strip("-")


def _params() -> list[Any]:
    out = []
    for c in CASES:
        marks = [pytest.mark.xfail(strict=True, reason=KNOWN_FAILURES[c.name])] if c.name in KNOWN_FAILURES else []
        out.append(pytest.param(c, id=_case_id(c.name), marks=marks))
    return out


def test_fast_cases_selected() -> None:
    """The fast set: unique names, none that trains or needs the shared run, every group but signals, every
    class; the subprocess sample covers several groups."""
    names = [c.name for c in CASES]
    assert len(set(names)) == len(names) == len({_case_id(n) for n in names})
    assert set(KNOWN_FAILURES) <= set(names), set(KNOWN_FAILURES) - set(names)
    assert all(c.runner is None and not c.needs_run and not c.trains for c in CASES)
    assert {c.klass for c in CASES} >= set(bad_inputs.FAST_KLASSES)
    assert {c.group for c in CASES} == {"config", "price-csv", "run-dir", "prices", "price-file", "outputs",
                                        "env-api", "run-file"}
    assert len({c.group for c in CASES if c.name in SUBPROCESS}) >= 5
    slow = [c.name for c in bad_inputs.build_cases() if not c.fast]
    assert "empty YAML file" in slow and "train --out on an existing run (no --resume)" in slow


def test_cases_by_class() -> None:
    """Every case names its class; each class has cases; one past-a-bound case per bound of each number
    field of the config (generated from the pydantic constraints, not listed by hand); one case per file a
    command reads and kind of damage."""
    cases = bad_inputs.build_cases()
    assert all(c.klass for c in cases)
    by_class = {k: [c for c in cases if c.klass == k] for k in bad_inputs.KLASSES}
    assert all(by_class.values()), [k for k, v in by_class.items() if not v]
    assert sum(map(len, by_class.values())) >= 160
    n_bounds = sum(len(f["bounds"]) for f in bad_inputs.config_numbers())
    assert len(by_class["1 config: past a bound"]) == n_bounds > 80
    assert {"sac.gamma", "users.types.0.home.arrival_mean_h", "federation.secagg.quantization_range"} <= {
        ".".join(map(str, f["path"])) for f in bad_inputs.config_numbers()}
    n_reads = sum(len(files) for _, files, _ in bad_inputs.RUN_READERS.values()) + len(bad_inputs.RESUME_READS)
    assert len(by_class["5 run file: missing, truncated, garbled"]) == n_reads * len(bad_inputs.DAMAGES) >= 50
    assert [c.name for c in cases if c.klass in bad_inputs.FAST_KLASSES and not c.fast
            and not c.name.startswith("run file: train --resume")] == []  # resuming trains: the benchmark's
    assert [c.name for c in cases if c.klass not in bad_inputs.FAST_KLASSES and c.klass in bad_inputs.KLASSES
            and c.fast] == []  # signals and concurrency train: the benchmark's


def _in_process(names: list[str], root: Path, env: dict[str, str]) -> dict[str, dict[str, Any]]:
    """The cases ``names``, in :data:`SHARDS` processes of ``bad_inputs.py --in-process``."""
    (root / "names.txt").write_text("\n".join(names) + "\n")

    def shard(k: int) -> list[dict[str, Any]]:
        out = root / f"shard{k}.json"
        cmd = [sys.executable, str(BENCHMARK), "--in-process", "--names", str(root / "names.txt"),
               "--shard", f"{k}/{SHARDS}", "--json", str(out), "--keep", str(root / f"shard{k}")]
        with (root / f"shard{k}.log").open("wb") as log:
            rc = subprocess.run(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, timeout=900).returncode
        assert rc == 0 and out.is_file(), f"in-process shard {k} failed (rc {rc}): see {root / f'shard{k}.log'}"
        return list(json.loads(out.read_text())["cases"])

    with ThreadPoolExecutor(SHARDS) as pool:
        return {r["case"]: r for rs in pool.map(shard, range(SHARDS)) for r in rs}


@pytest.fixture(scope="module")
def outcomes(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Run the cases selected in this session: {"in-process": name -> result, "subprocess": name -> result}."""
    selected = {item.callspec.params["case"].name for item in request.session.items
                if getattr(item, "module", None) is request.module and hasattr(item, "callspec")}
    caiso = bad_inputs.find_caiso()
    todo = [c for c in CASES if c.name in selected and (caiso is not None or not c.needs_caiso)]
    root = tmp_path_factory.mktemp("bad_inputs")
    cache = root / "cache"
    cache.mkdir()
    env = bad_inputs.cli_env(cache)
    t0 = time.time()
    in_process = _in_process([c.name for c in todo], root, env)
    t1 = time.time()
    sample = [(i, c) for i, c in enumerate(todo) if c.name in SUBPROCESS]

    def one(ic: tuple[int, Any]) -> dict[str, Any]:
        i, case = ic
        return bad_inputs.run_case(case, root / "subprocess", i, None, caiso, env)

    (root / "subprocess").mkdir()
    with ThreadPoolExecutor(2) as pool:
        sub = {r["case"]: r for r in pool.map(one, sample)}
    print(f"\n{len(todo)} bad-input cases in-process in {t1 - t0:.1f} s ({SHARDS} processes); "
          f"{len(sample)} of them as subprocesses in {time.time() - t1:.1f} s")
    return {"in-process": in_process, "subprocess": sub}


def _fail(case: Any, r: dict[str, Any], how: str, out: Path | None) -> None:
    tail = "\n".join(out.read_text(errors="replace").splitlines()[-25:]) if out and out.is_file() else "(no output)"
    pytest.fail(f"{case.name} [{case.group}, {how}]: {r['outcome']} (expected: {case.expected})\n"
                f"  {r['message']}\n--- last lines of the output ({out}):\n{tail}", pytrace=False)


@pytest.mark.parametrize("case", _params())
def test_bad_input(case: Any, outcomes: dict[str, Any], request: pytest.FixtureRequest) -> None:
    if case.needs_caiso:
        request.getfixturevalue("caiso_xlsx")  # skips where the workbook is absent (fails under CI)
    r = outcomes["in-process"].get(case.name)
    assert r is not None, f"{case.name} was not run (the CAISO workbook: {bad_inputs.find_caiso()})"
    if r["outcome"] not in bad_inputs.PASSING:
        _fail(case, r, "in-process", Path(r["dir"]) / "output.txt")
    sub = outcomes["subprocess"].get(case.name)
    if sub is not None:
        if sub["outcome"] not in bad_inputs.PASSING:
            _fail(case, sub, "subprocess", Path(sub["dir"]) / "output.txt")
        assert sub["outcome"] == r["outcome"], (
            f"{case.name}: {sub['outcome']} as a subprocess ({sub['message']}), {r['outcome']} in-process "
            f"({r['message']})")
