"""Faults around a run directory: signals, a second run, a full disk, corrupt and unreadable files.

Every command turns a file or I/O error into one line (exit code 2, no traceback). Tests run as
root, where a read-only directory still takes writes, so "cannot write" is a path under a regular
file (mkdir raises NotADirectoryError) or a monkeypatched write raising ENOSPC.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fedcharge.cli import app
from fedcharge.launch.supervisor import alive, descendants
from fedcharge.rundir import RunDir, RunDirBusyError, RunLock, lock
from fedcharge.rundir import files as rundir
from helpers import paper_sac, tiny_cfg
from test_evaluation_cli import fake_run

runner = CliRunner()
ENV = dict(os.environ, FLWR_TELEMETRY_ENABLED="0", FLWR_DISABLE_UPDATE_CHECK="1", COLUMNS="200")


def _one_line_error(result, *needles: str) -> None:
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output, result.output
    lines = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, result.output
    for n in needles:
        assert n in lines[0], result.output


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _flip(path: Path) -> None:
    b = bytearray(path.read_bytes())
    b[len(b) // 2] ^= 0xFF
    path.write_bytes(bytes(b))


# ----------------------------------------------------------------------------- atomic writes
def test_atomic_write_fsyncs_before_the_rename(tmp_path, monkeypatch):
    calls: list[str] = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append("fsync"), real_fsync(fd))[1])
    monkeypatch.setattr(os, "replace", lambda a, b: (calls.append("replace"), real_replace(a, b))[1])
    rundir.write_text(tmp_path / "a.txt", "x")
    assert calls[:2] == ["fsync", "replace"], calls
    assert (tmp_path / "a.txt").read_text() == "x"


def test_full_disk_leaves_no_temporary_file_and_the_old_file(tmp_path, monkeypatch):
    target = tmp_path / "w.npz"
    rundir.save_weights(target, {"a": np.zeros(3)})

    def enospc(file, **kw):
        Path(file).write_bytes(b"half")
        raise OSError(errno.ENOSPC, "No space left on device", str(file))

    monkeypatch.setattr(np, "savez", enospc)
    with pytest.raises(OSError):
        rundir.save_weights(target, {"a": np.ones(3)})
    assert [p.name for p in tmp_path.iterdir()] == ["w.npz"]
    with np.load(target) as z:
        assert (z["a"] == 0).all()


# ----------------------------------------------------------------------------- ownership
def test_lock_refuses_a_live_owner_and_takes_over_a_dead_ones(tmp_path):
    first = RunLock(tmp_path / "run.lock")
    first.acquire()
    with pytest.raises(RunDirBusyError, match="in use by another fedcharge run"):
        RunLock(tmp_path / "run.lock").acquire()
    first.release()
    assert not (tmp_path / "run.lock").exists()
    dead = subprocess.Popen(["true"])
    dead.wait()
    (tmp_path / "run.lock").write_text(json.dumps({"pid": dead.pid, "proc_start": "1", "started": "then"}))
    warnings: list[str] = []
    lock = RunLock(tmp_path / "run.lock", warn=warnings.append)
    lock.acquire()
    assert warnings and "stale lock" in warnings[0] and str(dead.pid) in warnings[0]
    assert json.loads((tmp_path / "run.lock").read_text())["pid"] == os.getpid()
    lock.release()


def test_a_second_train_into_a_locked_directory_is_refused(tmp_path):
    from fedcharge.launch.training import train

    owner = subprocess.Popen(["sleep", "60"])
    try:
        (tmp_path / "run.lock").write_text(json.dumps({"pid": owner.pid, "proc_start": lock._proc_start(owner.pid),
                                                        "started": "now"}))
        with pytest.raises(RunDirBusyError, match=f"pid {owner.pid}"):
            train(tiny_cfg(), tmp_path, progress=False)
        assert not (tmp_path / "config.yaml").exists() and (tmp_path / "run.lock").exists()
    finally:
        owner.kill()
        owner.wait()


def _old_run(path: Path) -> RunDir:
    run = RunDir(path)
    run.write_info({"mode": "federated", "rounds_completed": 5, "status": "completed"})
    run.write_config(tiny_cfg())
    run.save_global(5, {"actor.w": np.zeros(2)}, {"obs_dim": 1})
    for p in (run.evaluation_json, run.evaluation_csv, run.report, run.tb / "events.out.tfevents.old",
              run.week / "week.png"):
        rundir.write_text(p, "old")
    return run


def test_train_into_an_existing_run_refuses_without_overwrite(tmp_path):
    run = _old_run(tmp_path / "d")
    r = runner.invoke(app, ["train", "--out", str(run.path), "--rounds", "1"], env=ENV)
    _one_line_error(r, "already holds a run (5 rounds, completed)", "--overwrite", "--resume")
    assert run.weights_path("global", 5).is_file() and run.evaluation_json.is_file()
    r = runner.invoke(app, ["train", "--resume", str(run.path), "--overwrite"], env=ENV)
    assert r.exit_code == 2 and "give one of them" in r.output


def test_clear_run_removes_every_file_of_the_old_run(tmp_path):
    run = _old_run(tmp_path / "d")
    (run.path / "mine.txt").write_text("not a run file")
    run.clear_run()
    assert sorted(p.name for p in run.path.iterdir()) == ["mine.txt"]
    assert not run.holds_run()


# ----------------------------------------------------------------------------- stale results
def test_report_does_not_show_an_evaluation_of_older_checkpoints(tmp_path):
    from fedcharge.agent_setup import RunResources
    from fedcharge.evaluation.runs import evaluate_run, evaluation_is_current
    from fedcharge.report import build_report

    run_path, cfg = fake_run(tmp_path, sessions=2)
    evaluate_run(run_path, cfg, ["uncontrolled", "policy"])
    assert evaluation_is_current(run_path)
    rec = json.loads((run_path / "evaluation.json").read_text())["policy_source"]
    assert len(rec["checkpoints_sha256"]) == 64
    glob = RunResources(cfg).new_agent(seed=7)  # the run trained on: a newer global model
    RunDir(run_path).save_global(2, glob.get_weights(), glob.dims())
    assert not evaluation_is_current(run_path)
    page = build_report(run_path, cfg, tmp_path / "r.html", compute=False).read_text()
    assert "computed from older checkpoints" in page and "share of optimal savings" not in page


# ----------------------------------------------------------------------------- corrupt / unreadable files
@pytest.mark.parametrize("damage", [_truncate, _flip], ids=["truncated", "bit-flipped"])
@pytest.mark.parametrize("command", [["evaluate", "--controllers", "uncontrolled,policy"], ["simulate-week"],
                                     ["report"]])
def test_a_damaged_checkpoint_is_one_line(tmp_path, damage, command):
    run_path, _ = fake_run(tmp_path, sessions=2)
    ckpt = RunDir(run_path).weights_path("global", 1)  # the final round's: the policy each command uses
    damage(ckpt)
    r = runner.invoke(app, [command[0], str(run_path), *command[1:]], env=ENV)
    _one_line_error(r, str(ckpt))


def test_a_non_utf8_config_is_one_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_bytes(b"federation:\n  num_rounds: 3\n# caf\xe9 \xff\n")
    (tmp_path / "e").mkdir()  # evaluate needs an existing folder
    for args in (["demo", "-c", str(bad)], ["train", "-c", str(bad), "--out", str(tmp_path / "o")],
                 ["evaluate", str(tmp_path / "e"), "-c", str(bad)]):
        r = runner.invoke(app, args, env=ENV)
        _one_line_error(r, str(bad), "not UTF-8")
    r = runner.invoke(app, ["--debug", "demo", "-c", str(bad)], env=ENV)
    assert isinstance(r.exception, UnicodeDecodeError)  # --debug: the exception itself


def test_an_unwritable_out_is_one_line(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("a regular file")  # as root chmod does not stop writes: a path under a file does
    r = runner.invoke(app, ["train", "--out", str(blocker / "run"), "--rounds", "1"], env=ENV)
    _one_line_error(r, str(blocker / "run"), "Not a directory")
    r = runner.invoke(app, ["evaluate", str(blocker / "ev"), "--controllers", "uncontrolled"], env=ENV)
    _one_line_error(r, str(blocker / "ev"), "no run directory")  # refused before anything is written
    r = runner.invoke(app, ["evaluate", str(tmp_path), "--controllers", "uncontrolled", "-c", str(blocker / "c.yaml")],
                      env=ENV)
    _one_line_error(r, str(blocker / "c.yaml"))
    r = runner.invoke(app, ["plot", "trips", "--out", str(blocker / "t.png")], env=ENV)
    _one_line_error(r, str(blocker))  # mkdir of the parent: "File exists"


def test_a_corrupt_run_json_is_one_line(tmp_path):
    run_path, _ = fake_run(tmp_path, sessions=2)
    (run_path / "run.json").write_bytes(b'{"mode": "feder')
    r = runner.invoke(app, ["evaluate", str(run_path), "--controllers", "uncontrolled,policy"], env=ENV)
    _one_line_error(r, "run.json")


# ----------------------------------------------------------------------------- full disk in a run
@pytest.mark.slow
def test_a_full_disk_during_training_fails_cleanly(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = np.savez

    def savez(file, **kw):
        calls["n"] += 1
        if calls["n"] > 6:  # the initial model, then round 1's uploads and global model, then the disk is full
            raise OSError(errno.ENOSPC, "No space left on device", str(file))
        return real(file, **kw)

    monkeypatch.setattr(np, "savez", savez)
    cfg_path = tmp_path / "c.yaml"
    cfg_path.write_text(tiny_cfg(num_rounds=3).to_yaml())
    out = tmp_path / "run"
    r = runner.invoke(app, ["train", "-c", str(cfg_path), "--out", str(out)], env=ENV)
    assert r.exit_code == 2, r.output
    assert "No space left on device" in r.output and "Traceback" not in r.output
    info = RunDir(out).read_info()
    assert info["status"] == "failed" and "No space left" in info["error"]
    assert not list(out.rglob("*.tmp*")) and not (out / "run.lock").exists()


# ----------------------------------------------------------------------------- resume fallback
def test_a_run_stopped_before_its_first_round_resumes_from_the_start(tmp_path):
    """A signal while Flower starts leaves run.json with 0 rounds and no checkpoint: --resume starts the
    run from its initial model (federation.seed), as a new run would, instead of refusing; a run whose
    every round is damaged falls back to the same start, saying so."""
    from fedcharge.rundir.resume import resume_round

    run = RunDir(tmp_path)
    run.write_info({"mode": "federated", "status": "interrupted", "rounds_completed": 0})
    said: list[str] = []
    assert resume_round(run, 2, said.append) == 0 and said == []
    run.write_info({"mode": "federated", "status": "interrupted", "rounds_completed": 2})
    assert resume_round(run, 2, said.append) == 0
    assert "round 2 cannot be resumed from" in said[0] and "round 1 cannot be resumed from" in said[1]
    assert "continuing after round 0 from the initial model (federation.seed)" in said[2]
    assert run.read_info()["rounds_completed"] == 0


@pytest.mark.slow
def test_resume_falls_back_to_the_newest_intact_round(tmp_path, tiny_run):
    from fedcharge.launch.training import train

    out = tmp_path / "run"
    shutil.copytree(tiny_run, out)  # train(tiny_cfg(num_rounds=2, eval_every=0), out)
    run = RunDir(out)
    _truncate(run.weights_path("global"))
    _truncate(run.weights_path("global", 2))
    _flip(run.state.file(0, 2))
    warnings: list[str] = []

    class Console:
        def print(self, msg, **kw):
            warnings.append(str(msg))

    info = train(tiny_cfg(num_rounds=3, eval_every=0), out, resume=True, progress=False, console=Console())
    assert info["status"] == "completed" and info["rounds_completed"] == 3
    said = " ".join(warnings)
    assert "continuing after round 1" in said and "global_round_0001.npz" in said, said
    rounds = [int(r["round"]) for r in run.read_csv(run.rounds)]
    assert rounds == [1, 2, 3]
    run.load_weights("global")  # intact again


# ----------------------------------------------------------------------------- signals
def _start_train(cfg_path: Path, out: Path, log: Path) -> subprocess.Popen:
    # the output goes to a file: a pipe nobody reads until the end could fill up and stall the run
    with log.open("w") as f:
        return subprocess.Popen([sys.executable, "-m", "fedcharge.cli", "train", "-c", str(cfg_path), "--out",
                                 str(out)], env=ENV, stdout=f, stderr=subprocess.STDOUT)


def _wait_for_round(out: Path, proc: subprocess.Popen, log: Path, timeout: float = 300.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, log.read_text()
        if len(RunDir(out).read_csv(RunDir(out).rounds)) >= 1:
            return
        time.sleep(0.5)
    proc.kill()
    pytest.fail("no round completed")


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_ends_training_within_seconds_and_resume_continues(tmp_path, sig):
    cfg_path = tmp_path / "c.yaml"
    cfg_path.write_text(tiny_cfg(num_rounds=60).to_yaml())
    out = tmp_path / "run"
    log = tmp_path / "train.log"
    proc = _start_train(cfg_path, out, log)
    _wait_for_round(out, proc, log)
    children = descendants(proc.pid)
    assert children  # Ray's processes
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        proc.wait(timeout=25)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("the run did not end within 25 s of the signal:\n" + log.read_text()[-3000:])
    assert time.monotonic() - t0 < 25
    output = log.read_text()
    assert proc.returncode == 128 + sig, output
    assert "Traceback" not in output, output
    msg = [ln for ln in output.splitlines() if ln.startswith("interrupted")]
    assert len(msg) == 1 and sig.name in msg[0] and f"fedcharge train --resume {out}" in msg[0], output
    info = RunDir(out).read_info()
    assert info["status"] == "interrupted" and info["rounds_completed"] >= 1, info
    deadline = time.monotonic() + 10
    while [p for p in children if alive(p)] and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [p for p in children if alive(p)], "child processes left behind"
    assert not (out / "run.lock").exists()
    if sig == signal.SIGINT:
        done = info["rounds_completed"]
        r = subprocess.run([sys.executable, "-m", "fedcharge.cli", "train", "--resume", str(out),
                            "--rounds", str(done + 1)], env=ENV, capture_output=True, text=True, timeout=400)
        assert r.returncode == 0, r.stdout + r.stderr
        info = RunDir(out).read_info()
        assert info["status"] == "completed" and info["rounds_completed"] == done + 1
        assert [int(x["round"]) for x in RunDir(out).read_csv(RunDir(out).rounds)] == list(range(1, done + 2))


def test_a_run_without_its_config_is_refused_not_evaluated_with_the_defaults(tmp_path):
    run_path, _ = fake_run(tmp_path, sessions=2)
    (run_path / "config.yaml").unlink()
    for args in (["evaluate", str(run_path), "--controllers", "uncontrolled"], ["simulate-week", str(run_path)]):
        r = runner.invoke(app, args, env=ENV)
        _one_line_error(r, "holds a training run but no config.yaml", "--config")
    assert not (run_path / "evaluation.json").exists()


def test_cuda_on_a_jaxlib_without_cuda_is_a_clear_error():
    import jax

    from fedcharge.learner import SACAgent

    try:
        has_gpu = bool(jax.devices("gpu"))
    except RuntimeError:
        has_gpu = False
    if has_gpu:
        pytest.skip("this machine has CUDA: the refusal is for a jaxlib without it")
    with pytest.raises(ValueError, match=r"sac.device = 'cuda', but this jaxlib has no usable CUDA device"):
        SACAgent(29, -0.2, 0.2, paper_sac(device="cuda"))


def test_prices_show_refuses_a_negative_gap_fill(tmp_path):
    csv_path = tmp_path / "p.csv"
    csv_path.write_text("timestamp,price\n2017-01-01T00:00:00-08:00,20\n")
    r = runner.invoke(app, ["prices", "show", str(csv_path), "--fill-gaps", "-1"], env=ENV)
    assert r.exit_code == 2 and "-1" in r.output and "Traceback" not in r.output
