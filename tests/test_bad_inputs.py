"""The fast cases of benchmarks/bad_inputs.py (those that need no training round) as tests.

Each case runs ``python -m fedcharge.cli ...`` on a bad input in a folder of its own and is
classified by the benchmark (ok / clear / traceback / silent / lost / hang / error); a case passes
where its outcome is in ``PASSING`` (ok: handled correctly, clear: refused naming the problem).
A fast case (:attr:`Case.fast`) needs no shared tiny run, is not expected to train and is no
signal case. The selected cases run in one module-scoped fixture, two side by side (each is a
subprocess that imports fedcharge; some load torch and Flower before they refuse), and each
parametrised test reads its case's result. The cases on the real CAISO workbook skip where it is
absent (fail under FEDCHARGE_REQUIRE_DATA=1, as the ``caiso_xlsx`` fixture does).
"""

from __future__ import annotations

import importlib.util
import re
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

pytestmark = pytest.mark.slow  # ~110 cases of ~1-5 s each: about a minute on two cores

REPO = Path(__file__).resolve().parents[1]


def _load_benchmark() -> ModuleType:
    path = REPO / "benchmarks" / "bad_inputs.py"
    spec = importlib.util.spec_from_file_location("fedcharge_benchmark_bad_inputs", path)
    assert spec is not None and spec.loader is not None, path
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


bad_inputs = _load_benchmark()
#: up to this many cases of each class written from the classes (spread evenly over the class) run here
PER_CLASS = 6


def suite_cases(fast: list[Any]) -> list[Any]:
    """The fast cases the suite runs: every earlier case, and up to :data:`PER_CLASS` of each class of the
    generated list, evenly spread (the whole list: ``python benchmarks/bad_inputs.py --fast``)."""
    out = [c for c in fast if not c.klass.startswith(bad_inputs.KLASSES)]
    for k in bad_inputs.KLASSES:
        block = [c for c in fast if c.klass == k]
        step = max(1, -(-len(block) // PER_CLASS))
        out += block[::step]
    return out


ALL_FAST = bad_inputs.fast_cases()
CASES = suite_cases(ALL_FAST)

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
    """The selection: unique names, none that trains or needs the shared run, every group but signals."""
    names = [c.name for c in CASES]
    assert len(set(names)) == len(names) == len({_case_id(n) for n in names})
    assert set(KNOWN_FAILURES) <= set(names), set(KNOWN_FAILURES) - set(names)
    assert all(c.runner is None and not c.needs_run and not c.trains for c in ALL_FAST)
    assert {c.klass for c in CASES} == {c.klass for c in ALL_FAST}  # every class is represented here
    assert {c.group for c in CASES} == {"config", "price-csv", "run-dir", "prices", "price-file", "outputs", "env-api"}
    slow = [c.name for c in bad_inputs.build_cases() if not c.fast]
    assert "empty YAML file" in slow and "train --out on an existing run (no --resume)" in slow


def test_cases_by_class() -> None:
    """Every case names its class; each class of the issue has cases; one past-a-bound case per bound of
    each number field of the config (generated from the pydantic constraints, not listed by hand)."""
    cases = bad_inputs.build_cases()
    assert all(c.klass for c in cases)
    by_class = {k: [c for c in cases if c.klass == k] for k in bad_inputs.KLASSES}
    assert all(by_class.values()), [k for k, v in by_class.items() if not v]
    assert sum(map(len, by_class.values())) >= 160
    n_bounds = sum(len(f["bounds"]) for f in bad_inputs.config_numbers())
    assert len(by_class["1 config: past a bound"]) == n_bounds > 80
    assert {"sac.gamma", "users.types.0.home.arrival_mean_h", "federation.secagg.quantization_range"} <= {
        ".".join(map(str, f["path"])) for f in bad_inputs.config_numbers()}
    assert not [c.name for c in cases if c.klass.startswith(("1 ", "2 ", "3 ", "4 ")) and not c.fast]


@pytest.fixture(scope="module")
def outcomes(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Any]]:
    """Run the cases selected in this session (two at a time); name -> the benchmark's result."""
    selected = {item.callspec.params["case"].name for item in request.session.items
                if getattr(item, "module", None) is request.module and hasattr(item, "callspec")}
    caiso = bad_inputs.find_caiso()
    todo = [(i, c) for i, c in enumerate(CASES) if c.name in selected and (caiso is not None or not c.needs_caiso)]
    root = tmp_path_factory.mktemp("bad_inputs")
    cache = root / "cache"
    cache.mkdir()
    env = bad_inputs.cli_env(cache)
    t0 = time.time()

    def one(ic: tuple[int, Any]) -> dict[str, Any]:
        i, case = ic
        r = bad_inputs.run_case(case, root, i, None, caiso, env)
        r["output"] = root / f"case{i:02d}" / "output.txt"
        return r

    with ThreadPoolExecutor(2) as pool:
        results = {r["case"]: r for r in pool.map(one, todo)}
    print(f"\n{len(todo)} bad-input cases in {time.time() - t0:.1f} s (2 at a time)")
    return results


@pytest.mark.parametrize("case", _params())
def test_bad_input(case: Any, outcomes: dict[str, dict[str, Any]], request: pytest.FixtureRequest) -> None:
    if case.needs_caiso:
        request.getfixturevalue("caiso_xlsx")  # skips where the workbook is absent (fails under CI)
    r = outcomes.get(case.name)
    assert r is not None, f"{case.name} was not run (the CAISO workbook: {bad_inputs.find_caiso()})"
    if r["outcome"] not in bad_inputs.PASSING:
        out: Path = r["output"]
        tail = "\n".join(out.read_text(errors="replace").splitlines()[-25:]) if out.is_file() else "(no output file)"
        pytest.fail(f"{case.name} [{case.group}]: {r['outcome']} (expected: {case.expected})\n"
                    f"  {r['message']}\n--- last lines of the output ({out}):\n{tail}", pytrace=False)
