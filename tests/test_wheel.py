"""The installed wheel works from outside the repository.

The checkout is built into a wheel (``pip wheel``), the wheel installed with ``pip install --target``
into a fresh folder, and the installed ``fedcharge`` command run from another working directory, in
an environment where the checkout's ``src`` cannot be imported: ``fedcharge`` must come from the
wheel, its dependencies (numpy, jax, flwr, ...) from this environment's site-packages.

How the checkout is kept out: PYTHONPATH = SHIM:TARGET, where SHIM holds a ``sitecustomize.py``
that (after site-packages' ``.pth`` files ran) puts TARGET first on ``sys.path`` and drops the
editable install: ``sys.path`` entries that hold a ``fedcharge`` package but no ``*.dist-info``
(the ``.pth``'s ``<checkout>/src``) and setuptools' editable finders
(``__editable___fedcharge_*_finder`` in ``sys.meta_path`` / ``sys.path_hooks``, the newer editable
mode; appended after the PathFinder, so TARGET would win anyway). site-packages stays (the
dependencies; a non-editable fedcharge there is behind TARGET). PYTHONPATH is inherited, so the
same holds in Ray's workers and the SuperLink's processes. :func:`installed` checks it
(``fedcharge.__file__`` inside TARGET) before any run.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
#: top-level folders of the checkout that are not part of the source (as in .gitignore)
_NOT_SOURCE = {".git", "build", "dist", "runs", "out", "venv", ".pytest_cache", ".hypothesis", ".mypy_cache"}

SHIM = '''\
"""Test shim (tests/test_wheel.py): fedcharge comes from {target!r}, not from a source tree."""
import glob
import os
import sys

_TARGET = os.path.realpath({target!r})


def _source_tree(entry):
    """A path entry that holds a fedcharge package but is no install location (no *.dist-info):
    the editable install's <checkout>/src; or setuptools' editable finder placeholder."""
    if not isinstance(entry, str):
        return False
    if entry.startswith("__editable__"):
        return True
    path = os.path.realpath(entry or os.getcwd())
    return path == _TARGET or (os.path.isdir(os.path.join(path, "fedcharge"))
                               and not glob.glob(os.path.join(glob.escape(path), "*.dist-info")))


def _editable(obj):
    return str(getattr(obj, "__module__", "") or "").startswith("__editable__")


sys.path[:] = [_TARGET] + [p for p in sys.path if not _source_tree(p)]
sys.meta_path[:] = [f for f in sys.meta_path if not _editable(f)]
sys.path_hooks[:] = [h for h in sys.path_hooks if not _editable(h)]
sys.path_importer_cache.clear()
'''


@dataclass
class Installed:
    wheel: Path
    target: Path
    command: Path  # TARGET/bin/fedcharge, the installed console script
    env: dict[str, str]
    root: Path  # scratch folder of this module (not a parent of the checkout)

    def workdir(self, name: str) -> Path:
        d = self.root / "work" / name
        d.mkdir(parents=True)
        return d


def _copy_source(dst: Path) -> None:
    """The checkout's source files (no .git, virtualenvs, build outputs, caches) into ``dst``: the
    wheel is built from a snapshot, so a stale ``build/lib`` of the checkout cannot leak into it
    and the build writes nothing into the checkout."""

    def ignore(folder: str, names: list[str]) -> set[str]:
        top = Path(folder).resolve() == REPO
        return {n for n in names if n == "__pycache__" or n.endswith((".pyc", ".egg-info"))
                or (top and (n in _NOT_SOURCE or n.startswith(".venv")))}

    shutil.copytree(REPO, dst, ignore=ignore, symlinks=True)


def _pip(args: list[str], timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pip", "--disable-pip-version-check", *args], capture_output=True,
                          text=True, timeout=timeout)


def _build_wheel(src: Path, out: Path) -> Path:
    res = _pip(["wheel", str(src), "--no-deps", "-w", str(out)], timeout=300)
    if res.returncode != 0:  # e.g. no registry to fetch the build requirements from: build with this env's
        first = res.stdout[-2000:] + res.stderr[-2000:]
        res = _pip(["wheel", str(src), "--no-deps", "--no-build-isolation", "-w", str(out)], timeout=300)
        if res.returncode != 0:
            pytest.fail(f"pip wheel failed (isolated):\n{first}\n(--no-build-isolation):\n"
                        f"{res.stdout[-2000:]}{res.stderr[-2000:]}")
    wheels = sorted(out.glob("fedcharge-*.whl"))
    assert len(wheels) == 1, f"expected one fedcharge wheel in {out}, got {wheels}"
    return wheels[0]


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Installed:
    t0 = time.time()
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src-snapshot"
    _copy_source(src)
    wheel = _build_wheel(src, root / "dist")
    # TARGET sits two folders below root: nothing of the checkout (no pyproject.toml) in its parents
    target = root / "site" / "target"
    res = _pip(["install", "--no-deps", "--no-compile", "--target", str(target), str(wheel)], timeout=300)
    assert res.returncode == 0, f"pip install --target failed:\n{res.stdout[-2000:]}{res.stderr[-2000:]}"
    command = target / "bin" / "fedcharge"
    assert command.is_file(), f"the wheel installed no `fedcharge` command: {sorted(os.listdir(target))}"
    shim = root / "shim"
    shim.mkdir()
    (shim / "sitecustomize.py").write_text(SHIM.format(target=str(target)))
    cache = root / "cache"
    cache.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONHOME", "PYTHONSTARTUP", "PYTHONSAFEPATH")}
    env.update(PYTHONPATH=os.pathsep.join([str(shim), str(target)]), PYTHONNOUSERSITE="1",
               FLWR_TELEMETRY_ENABLED="0", FLWR_DISABLE_UPDATE_CHECK="1", FEDCHARGE_CACHE=str(cache),
               COLUMNS="200", NO_COLOR="1", TERM="dumb", PYTHONUNBUFFERED="1")
    inst = Installed(wheel, target, command, env, root)
    # the environment really imports the wheel's fedcharge (else every run below tests the checkout)
    where = _python(inst, "import fedcharge; print(fedcharge.__file__)").strip().splitlines()[-1]
    if not Path(where).resolve().is_relative_to(target.resolve()):
        pytest.fail(f"with PYTHONPATH={env['PYTHONPATH']}, fedcharge is imported from {where}, not from the "
                    f"wheel installed in {target}")
    print(f"\nwheel {wheel.name} built and installed in {time.time() - t0:.1f} s")
    return inst


def _python(inst: Installed, code: str, *args: str) -> str:
    """``python -c code args`` in the wheel's environment, from a folder outside the checkout."""
    cwd = inst.root / "work"
    cwd.mkdir(exist_ok=True)
    res = subprocess.run([sys.executable, "-c", code, *args], cwd=cwd, env=inst.env, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, f"python -c {code!r} failed:\n{res.stdout}{res.stderr}"
    return res.stdout


def _run(inst: Installed, args: list[str], cwd: Path, timeout: float) -> tuple[int, str]:
    """The installed ``fedcharge`` command, in its own process group (killed afterwards: stray Ray workers)."""
    log = cwd / "output.txt"
    with log.open("wb") as f:
        p = subprocess.Popen([str(inst.command), *args], cwd=cwd, env=inst.env, stdout=f, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, start_new_session=True)
        try:
            rc: int | None = p.wait(timeout)
        except subprocess.TimeoutExpired:
            rc = None
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        if rc is None:
            p.wait()
    out = log.read_text(errors="replace")
    if rc is None:
        pytest.fail(f"`fedcharge {' '.join(args)}` did not end within {timeout:.0f} s:\n{out[-3000:]}")
    return rc, out


def _check_run(run: Path, rounds: int, agents: list[str], out: str) -> None:
    """What a completed ``rounds``-round run of ``agents`` leaves in its run directory."""
    info = json.loads((run / "run.json").read_text())
    assert info["status"] == "completed", info
    assert info["rounds_completed"] == rounds and info["num_rounds"] == rounds, info
    assert info["agents"] == agents, info
    assert info.get("failures_count", 0) == 0, info.get("failures")
    with (run / "metrics.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    seen = sorted((int(r["round"]), int(r["agent"])) for r in rows)
    assert seen == [(k, a) for k in range(1, rounds + 1) for a in range(len(agents))], seen
    for r in rows:
        assert r["status"] == "ok", r
        assert r["user_type"] == agents[int(r["agent"])], r
        assert math.isfinite(float(r["reward"])), r
    with (run / "rounds.csv").open(newline="") as f:
        assert [int(r["round"]) for r in csv.DictReader(f)] == list(range(1, rounds + 1))
    ckpt = run / "checkpoints" / "global_latest.npz"
    assert ckpt.is_file(), sorted(p.name for p in (run / "checkpoints").iterdir())
    with np.load(ckpt) as z:
        assert z.files, f"{ckpt} holds no arrays"
        assert all(np.isfinite(z[k]).all() for k in z.files if np.issubdtype(z[k].dtype, np.number))
    assert (run / "config.yaml").is_file()
    assert f"done: {rounds} rounds" in out, out[-2000:]


def _agents(inst: Installed, config: Path | None) -> list[str]:
    """The agents of ``config`` (None: the default set-up), as the installed package resolves it."""
    code = ("import json, sys\nfrom fedcharge.config import load_config\n"
            "print(json.dumps(list(load_config(sys.argv[1] if len(sys.argv) > 1 else None).federation.agents)))")
    out = _python(inst, code, *([str(config)] if config else []))
    return list(json.loads(out.strip().splitlines()[-1]))


def test_wheel_holds_every_file_of_the_package(installed: Installed) -> None:
    """Every module and data file under src/fedcharge (as built) is in the wheel and installed."""
    src = installed.root / "src-snapshot" / "src"
    want = {p.relative_to(src).as_posix() for p in (src / "fedcharge").rglob("*")
            if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"}
    with zipfile.ZipFile(installed.wheel) as z:
        have = {n for n in z.namelist() if n.startswith("fedcharge/")}
    assert sorted(want - have) == [], "files of src/fedcharge missing from the wheel"
    assert sorted((installed.target / n).as_posix() for n in want if not (installed.target / n).is_file()) == []


def test_installed_package_is_the_wheels(installed: Installed) -> None:
    out = _python(installed, "import fedcharge, numpy, jax, flwr\n"
                             "print(fedcharge.__file__); print(numpy.__file__); print(jax.__file__)\n"
                             "print(flwr.__file__)")
    fed, *deps = [Path(x) for x in out.split()]
    assert fed.resolve().is_relative_to(installed.target.resolve()), fed
    for d in deps:  # the dependencies: this environment's, not copies in TARGET
        assert not d.resolve().is_relative_to(installed.target.resolve()), d


def test_train_paper_config_from_outside(installed: Installed) -> None:
    """``fedcharge train --config <checkout>/configs/paper.yaml --rounds 1`` from another folder."""
    config = REPO / "configs" / "paper.yaml"
    cwd = installed.workdir("paper")
    out_dir = installed.root / "runs" / "paper"  # --out outside the working directory, too
    rc, out = _run(installed, ["train", "--config", str(config), "--rounds", "1", "--out", str(out_dir)], cwd,
                   timeout=420)
    assert rc == 0, out[-3000:]
    _check_run(out_dir, 1, _agents(installed, config), out)
    assert sorted(p.name for p in cwd.iterdir()) == ["output.txt"], "the run wrote into the working directory"


def test_train_embedded_default(installed: Installed) -> None:
    """``fedcharge train --rounds 1`` with the set-up shipped in the wheel (no file of the checkout)."""
    cwd = installed.workdir("default")
    rc, out = _run(installed, ["train", "--rounds", "1", "--out", "run"], cwd, timeout=420)
    assert rc == 0, out[-3000:]
    _check_run(cwd / "run", 1, _agents(installed, None), out)


def test_train_superlink_runtime(installed: Installed) -> None:
    """``fedcharge train --runtime superlink --rounds 1``: ``flwr run`` of the Flower app the wheel
    ships (no pyproject.toml of the checkout to find)."""
    cwd = installed.workdir("superlink")
    rc, out = _run(installed, ["train", "--runtime", "superlink", "--rounds", "1", "--out", "run"], cwd,
                   timeout=300)
    flwr_log = cwd / "run" / "flwr-run.log"
    assert rc == 0, out[-3000:] + (f"\n--- {flwr_log}:\n" + flwr_log.read_text()[-3000:] if flwr_log.is_file() else "")
    _check_run(cwd / "run", 1, _agents(installed, None), out)
