"""Deployment runtime: a real SuperLink and SuperNodes on loopback, `flwr run`.

Starts ``flower-superlink --insecure`` and ``flower-supernode --insecure --node-config
'agent-index=i ...'`` on free ports, runs with ``flwr run`` (``FLWR_HOME`` in a temp dir) and ends
every process it started (process groups, then any descendant left). Three SuperNodes, 2 rounds
under SecAgg+: the saved global model is the mean of the three agents' models, none of which the
server holds. Ten SuperNodes, one SIGKILLed in the middle of round 2
(``federation.min_available_nodes: 9``): the others go on, nothing of theirs is lost, and the
global model is the exact mean of their uploads.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fedcharge.launch.runtime import QUIET_ENV
from fedcharge.launch.supervisor import alive, free_port, kill_tree, wait_port
from fedcharge.rundir import RunDir
from helpers import paper_config

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _tiny_yaml(path: Path, **fed) -> Path:

    cfg = paper_config()
    cfg.prices.model_days = 45
    cfg.sac.learning_starts = 8
    cfg.sac.batch_size = 8
    cfg.sac.buffer_size = 2000
    cfg.federation.num_rounds = 2
    cfg.federation.eval_every = 0
    cfg.fleet.size = fed.pop("fleet_size", None)
    for k, v in fed.items():
        if isinstance(v, dict):  # a sub-section, e.g. secagg={"enabled": True}
            for kk, vv in v.items():
                setattr(getattr(cfg.federation, k), kk, vv)
        else:
            setattr(cfg.federation, k, v)
    path.write_text(cfg.to_yaml())
    return path


class Loopback:
    """A real SuperLink and ``n`` SuperNodes (``agent-index`` 0..n-1, each with its own ``state-dir``) on
    free loopback ports, ``FLWR_HOME`` in ``tmp``; :meth:`close` ends every process it started
    (process groups, then any descendant left) and says which ones would not go."""

    def __init__(self, tmp: Path, n: int = 3) -> None:
        self.tmp, self.n = tmp, n
        self.env = dict(os.environ)
        self.env.update(QUIET_ENV)
        self.env["FLWR_HOME"] = str(tmp / "flwr-home")
        self.env["PATH"] = f"{BIN}{os.pathsep}{self.env.get('PATH', '')}"
        (tmp / "flwr-home").mkdir()
        self.http = free_port()  # Flower 1.42: Control, Fleet and Runtime APIs share one HTTP port
        self.procs: list[subprocess.Popen] = []
        self.logs: list = []
        try:
            self._start_all()
        except BaseException:
            self.close()
            raise

    def _start_all(self) -> None:
        tmp = self.tmp
        link = self.start("superlink", [
            str(BIN / "flower-superlink"), "--insecure", "--host", "127.0.0.1", "--port", str(self.http),
            "--disable-runtime-dependency-installation"])  # its state in memory (Flower's default)
        wait_port(self.http, link, 60, "flower-superlink", tmp / "superlink.log")
        self.nodes = [self.start(f"supernode{i}", [
            str(BIN / "flower-supernode"), "--insecure", "--superlink", f"127.0.0.1:{self.http}",
            "--port", str(free_port()),
            "--node-config", f'agent-index={i} state-dir="{tmp / f"node{i}"}"']) for i in range(self.n)]
        (tmp / "flwr-home" / "config.toml").write_text(
            f'[superlink]\ndefault = "loopback"\n\n[superlink.loopback]\naddress = "127.0.0.1:{self.http}"\n'
            "insecure = true\n")

    def start(self, name: str, cmd: list[str]) -> subprocess.Popen:
        """Start ``cmd`` in its own session, logging to ``tmp/<name>.log``."""
        f = (self.tmp / f"{name}.log").open("w")
        self.logs.append(f)
        p = subprocess.Popen(cmd, env=self.env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True,
                             cwd=self.tmp)
        self.procs.append(p)
        return p

    def close(self) -> list[int]:
        """End every process started; the pids still alive afterwards (none expected)."""
        pids = [p.pid for p in self.procs]
        for p in reversed(self.procs):
            kill_tree(p)
        for f in self.logs:
            f.close()
        return [p for p in pids if alive(p)]


@pytest.mark.slow
def test_superlink_and_three_supernodes_with_secagg_on_loopback(tmp_path):
    """Three SuperNodes, two rounds under SecAgg+: the server holds no agent's upload, and the global
    model is the mean of the weights the nodes kept (their own state files, in their node-local
    state-dir) within the quantisation error 2 * clipping_range / quantization_range."""
    from fedcharge.learner import SACAgent

    out = tmp_path / "run"
    cfg_path = _tiny_yaml(tmp_path / "tiny.yaml", secagg={"enabled": True})
    net = Loopback(tmp_path)
    try:
        rc = f'config-path="{cfg_path}" out-dir="{out}" num-server-rounds=2'
        res = subprocess.run([str(BIN / "flwr"), "run", str(REPO), "loopback", "--stream", "--run-config", rc],
                             env=net.env, cwd=tmp_path, capture_output=True, text=True, timeout=400)
        assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
        run = json.loads((out / "run.json").read_text())
        assert run["status"] == "completed" and run["rounds_completed"] == 2 and run["secure_aggregation"], run
        assert not list(RunDir(out).checkpoints.glob("agent_*")), "the server kept an agent's weights"
        g = RunDir(out).load_weights("global", round=2)
        own = [SACAgent.load(tmp_path / f"node{i}" / f"agent_{i}_r0002.npz").get_weights() for i in range(3)]
        assert set(g) == set(own[0])
        for k in g:
            np.testing.assert_allclose(g[k], np.mean([w[k] for w in own], axis=0), rtol=0, atol=2 * 8.0 / 2**22 * 1.01)
        assert not all(np.array_equal(own[0][k], own[1][k]) for k in g), "agents trained differently"
    finally:
        left = net.close()
    assert not left, f"processes left running: {left}"


@pytest.mark.slow
def test_a_dead_supernode_costs_its_replies_not_the_run(tmp_path):
    """Ten SuperNodes; the last one's SuperNode is SIGKILLed in the middle of round 2 (min 9 nodes; the
    round timeout below Flower's 180-s object-push session): the run completes with the nine others,
    every round of the killed agent after its death is a failure recorded for it, no reply of a live
    agent is lost, and every round has its global checkpoint, the mean of the live agents' uploads."""
    n, rounds = 10, 3
    dead = n - 1
    out = tmp_path / "run"
    cfg_path = _tiny_yaml(tmp_path / "tiny.yaml", fleet_size=n, num_rounds=rounds, min_available_nodes=n - 1,
                          min_train_nodes=n - 1, round_timeout_s=150.0)
    net = Loopback(tmp_path, n=n)
    env, nodes, procs, logs = net.env, net.nodes, net.procs, net.logs
    try:
        flwr = [str(BIN / "flwr")]
        deadline = time.monotonic() + 120  # with min n - 1 nodes, round 1 must not start before all are up
        while time.monotonic() < deadline:
            ls = subprocess.run(flwr + ["supernode", "list", "loopback", "--format", "json"], env=env, cwd=tmp_path,
                                capture_output=True, text=True, timeout=30)
            if ls.stdout.count('"online"') >= n:
                break
            time.sleep(0.5)
        else:
            pytest.fail(f"{n} SuperNodes did not come online: {ls.stdout[-2000:]} {ls.stderr[-2000:]}")
        rc = f'config-path="{cfg_path}" out-dir="{out}" num-server-rounds={rounds}'
        run_log = (tmp_path / "flwr-run.log").open("w")
        logs.append(run_log)
        runner = subprocess.Popen(flwr + ["run", str(REPO), "loopback", "--stream", "--run-config", rc], env=env,
                                  cwd=tmp_path, stdout=run_log, stderr=subprocess.STDOUT, start_new_session=True)
        procs.append(runner)
        deadline = time.monotonic() + 400
        while not (RunDir(out).rounds.is_file() and len(RunDir(out).rounds.read_text().splitlines()) >= 2):
            assert runner.poll() is None and time.monotonic() < deadline, (
                (tmp_path / "flwr-run.log").read_text()[-3000:])
            time.sleep(0.2)
        time.sleep(2.0)  # round 2 has started: its messages are out
        os.killpg(nodes[dead].pid, signal.SIGKILL)  # the SuperNode and its ClientApp process
        nodes[dead].wait(10)
        assert runner.wait(600) == 0, (tmp_path / "flwr-run.log").read_text()[-3000:]
        run = json.loads((out / "run.json").read_text())
        assert run["status"] == "completed" and run["rounds_completed"] == rounds, run
        assert run["failures"] and all(f["agent"] == dead for f in run["failures"]), run["failures"]
        assert run["status_detail"].startswith("completed with failures") and f"agent {dead}" in run["status_detail"]
        with RunDir(out).metrics.open() as f:
            rows = [(int(r["round"]), r["agent"], r["status"]) for r in csv.DictReader(f)]
        for r in range(1, rounds + 1):  # the live agents: nothing lost
            assert all((r, str(a), "ok") in rows for a in range(n - 1)), rows
        assert (1, str(dead), "ok") in rows, rows
        assert min(f["round"] for f in run["failures"]) == 2  # killed before it could reply in round 2
        assert all((r, str(dead), "failed") in rows for r in range(2, rounds + 1)), rows
        assert all(row[1] != "" for row in rows), "every failure belongs to an agent"
        for r in range(rounds + 1):
            RunDir(out).load_weights("global", round=r)
        for i in range(n - 1):  # each live node kept its state in its own node-local directory
            assert (tmp_path / f"node{i}" / f"agent_{i}_r{rounds:04d}.npz").is_file()
        g, ups = RunDir(out).load_weights("global", round=rounds), [RunDir(out).load_weights(i) for i in range(n - 1)]
        for k in g:  # the last round averages the live agents' uploads
            np.testing.assert_allclose(g[k], np.mean([u[k] for u in ups], axis=0), rtol=1e-5, atol=1e-6)
        assert not all(np.array_equal(ups[0][k], ups[1][k]) for k in g), "agents trained differently"
    finally:
        left = net.close()
    assert not left, f"processes left running: {left}"
