"""Deployment runtime: a real SuperLink and SuperNodes on loopback, `flwr run`.

Starts ``flower-superlink --insecure`` and ``flower-supernode --insecure --node-config
'agent-index=i ...'`` on free ports, runs with ``flwr run`` (``FLWR_HOME`` in a temp dir) and ends
every process it started (process groups, then any descendant left). Three SuperNodes, 2 rounds
under SecAgg+: the saved global model is the mean of the three agents' models, none of which the
server holds. Ten SuperNodes, one SIGKILLed in the middle of round 2
(``federation.min_available_nodes: 9``): the others go on, nothing of theirs is lost, and the
global model is the exact mean of their uploads. configs/fleet-private.yaml (pretraining, Poisson sampling, DP,
SecAgg+), shrunk: its pretraining by ``fedcharge train --pretrain-only``, then 5 SuperNodes, one SIGKILLed in
the middle of round 2: the round completes and releases the noised fixed-denominator mean.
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


@pytest.mark.slow
def test_the_private_fleet_config_on_the_deployment_runtime_completes_a_round_an_ev_drops_out_of(tmp_path):
    """configs/fleet-private.yaml (a pretraining on simulated EVs, Poisson sampling, DP, SecAgg+) as an operator
    deploys it, shrunk to what a 2-core machine runs (5 EVs, each asked with probability 1, a one-round
    pretraining of 3 simulated EVs, tiny SAC, 2 rounds): ``fedcharge train --pretrain-only`` trains the
    pretraining, a SuperLink and 5 SuperNodes run the fleet rounds with ``flwr run``, and EV 4's SuperNode is
    SIGKILLed in the middle of round 2, once it has trained (its state file written) and before the round is
    recorded. Round 2 still completes and is released: its global model is round 1's plus the EVs' clipped
    updates summed over the expected cohort 5 plus noise of std sigma C / 5; both rounds are accounted."""
    from fedcharge.config import load_config
    from fedcharge.federation.privacy import epsilon_after
    from fedcharge.learner import SACAgent

    n, dead, rounds = 5, 4, 2
    cfg = load_config(REPO / "configs" / "fleet-private.yaml", overrides={
        "fleet": {"size": n}, "prices": {"model_days": 45},
        "sac": {"learning_starts": 8, "batch_size": 8, "buffer_size": 2000},
        "pretrain": {"rounds": 1, "evs": 3, "episodes_per_round": 1},
        "federation": {"num_rounds": rounds, "episodes_per_round": 2, "fraction_train": 1.0, "eval_every": 0,
                       "min_available_nodes": n - 1, "round_timeout_s": 150.0, "dp": {"max_epsilon": None}}})
    assert cfg.federation.sampling == "poisson" and cfg.federation.dp.enabled and cfg.federation.secagg.enabled
    cfg_path, out = tmp_path / "private.yaml", tmp_path / "run"
    cfg_path.write_text(cfg.to_yaml())
    env = dict(os.environ) | QUIET_ENV
    pre = subprocess.run([str(BIN / "fedcharge"), "train", "--config", str(cfg_path), "--out", str(out),
                          "--pretrain-only"], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert pre.returncode == 0, pre.stdout[-3000:] + pre.stderr[-3000:]
    assert "its pretraining only: 1 round on 3 simulated EVs" in " ".join(pre.stdout.split()), pre.stdout
    assert RunDir(out / "pretrain").final_round() == 1 and not RunDir(out).info.is_file()

    net = Loopback(tmp_path, n=n)
    try:
        rc = f'config-path="{cfg_path}" out-dir="{out}" num-server-rounds={rounds}'
        runner = net.start("flwr-run", [str(BIN / "flwr"), "run", str(REPO), "loopback", "--stream",
                                        "--run-config", rc])
        trained = tmp_path / f"node{dead}" / f"agent_{dead}_r0002.npz"  # written before its masked reply
        deadline = time.monotonic() + 400
        while not trained.is_file():
            assert runner.poll() is None and time.monotonic() < deadline, (
                (tmp_path / "flwr-run.log").read_text()[-3000:])
            time.sleep(0.05)
        os.killpg(net.nodes[dead].pid, signal.SIGKILL)  # the SuperNode and its ClientApp process
        recorded = RunDir(out).rounds.read_text().splitlines()
        assert len(recorded) == 2, f"round 2 was over before the kill: {recorded}"  # the header and round 1
        assert runner.wait(600) == 0, (tmp_path / "flwr-run.log").read_text()[-3000:]
    finally:
        left = net.close()
    assert not left, f"processes left running: {left}"
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "completed" and run["rounds_completed"] == rounds and run["secure_aggregation"], run
    assert all(f["agent"] == dead for f in run["failures"]), run["failures"]
    with RunDir(out).rounds.open() as f:
        rows = list(csv.DictReader(f))
    assert [r["aggregated"] for r in rows] == ["1", "1"] and rows[0]["agents"] == "0 1 2 3 4", rows
    agents = [int(a) for a in rows[1]["agents"].split()]
    assert set(range(n - 1)) <= set(agents), rows  # the live EVs: all in round 2
    assert run["privacy"]["spent"]["releases"] == rounds
    assert run["privacy"]["spent"]["epsilon"] == pytest.approx(epsilon_after(cfg, rounds), rel=1e-6)

    rd, flat = RunDir(out), lambda w: np.concatenate([w[k].ravel() for k in sorted(w)])
    g1, g2 = flat(rd.load_weights("global", round=1)), flat(rd.load_weights("global", round=2))
    c, sigma = cfg.federation.dp.clipping_norm, cfg.federation.dp.noise_multiplier
    clipped = []
    for a in agents:
        u = flat(SACAgent.load(tmp_path / f"node{a}" / f"agent_{a}_r0002.npz").get_weights()) - g1
        clipped.append(u * min(1.0, c / float(np.linalg.norm(u))))
    noise = g2 - (g1 + np.sum(clipped, axis=0) / n)
    assert noise.std() == pytest.approx(sigma * c / n, rel=0.03) and abs(noise.mean()) < 0.01 * sigma * c
