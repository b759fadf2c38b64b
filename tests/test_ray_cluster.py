"""A fleet simulation on an existing Ray cluster (federation.ray_address / RAY_ADDRESS): a real `ray start --head`
on 127.0.0.1 and a second, worker node, as a user starts them."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fedcharge.launch.runtime import ray_cluster, ray_init_args
from fedcharge.launch.supervisor import free_port
from helpers import tiny_cfg

RAY = str(Path(sys.executable).parent / "ray")


def _kill_cluster(temp_dir: Path) -> None:
    """SIGKILL every process of the cluster under ``temp_dir`` (its GCS, raylets and workers name it), and only
    those: `ray stop` would stop every Ray instance on the machine, other tests' too."""
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            cmd = (proc / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if str(temp_dir) in cmd:
            try:
                os.kill(int(proc.name), signal.SIGKILL)
            except OSError:
                pass


def test_the_cluster_is_the_configs_then_ray_address_and_its_resources_are_its_own(tmp_path, monkeypatch):
    """federation.ray_address wins over RAY_ADDRESS; with neither a private instance with this machine's CPUs
    (address 'local': an exported RAY_ADDRESS cannot half-join it); joining a cluster asks for no resources."""
    cfg = tiny_cfg()
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert ray_cluster(cfg) is None
    private = ray_init_args(None, tmp_path)
    assert private["address"] == "local" and private["num_cpus"] == (os.cpu_count() or 1) and private["num_gpus"] == 0
    assert Path(private["_temp_dir"]).is_dir()
    monkeypatch.setenv("RAY_ADDRESS", "10.0.0.5:6379")
    assert ray_cluster(cfg) == "10.0.0.5:6379"
    cfg.federation.ray_address = "127.0.0.1:7000"
    assert ray_cluster(cfg) == "127.0.0.1:7000"
    joined = ray_init_args("127.0.0.1:7000", tmp_path / "x")
    assert joined["address"] == "127.0.0.1:7000" and not {"num_cpus", "num_gpus", "_temp_dir"} & set(joined)


@pytest.mark.slow
def test_a_fleet_trains_on_a_ray_cluster_of_two_nodes_its_clients_on_the_worker(tmp_path, monkeypatch):
    """`ray start --head` on 127.0.0.1 offering no CPU, then a worker node with 2: a 6-EV fleet, 3 a round, runs
    every client on the worker node (the head has no CPU to give them) through RAY_ADDRESS, and completes."""
    from fedcharge.launch.training import train

    temp = Path("/tmp") / f"fcraytest-{os.getpid()}"  # Ray's socket paths must stay short
    port = free_port()
    env = os.environ | {"RAY_USAGE_STATS_ENABLED": "0", "RAY_DEDUP_LOGS": "0"}
    env.pop("RAY_ADDRESS", None)
    try:
        subprocess.run([RAY, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=0",
                        "--num-gpus=0", "--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={temp}"],
                       env=env, check=True, capture_output=True, timeout=120)
        subprocess.run([RAY, "start", f"--address=127.0.0.1:{port}", "--node-ip-address=127.0.0.1", "--num-cpus=2",
                        "--num-gpus=0", "--disable-usage-stats"],
                       env=env, check=True, capture_output=True, timeout=120)
        out = subprocess.run([RAY, "status", f"--address=127.0.0.1:{port}"], env=env, capture_output=True, text=True,
                             timeout=60).stdout
        deadline = time.monotonic() + 30
        while "2.0 CPU" not in out and time.monotonic() < deadline:  # the worker registers with the head
            time.sleep(1)
            out = subprocess.run([RAY, "status", f"--address=127.0.0.1:{port}"], env=env, capture_output=True,
                                 text=True, timeout=60).stdout
        assert "2.0 CPU" in out, out

        monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{port}")
        cfg = tiny_cfg(num_rounds=2, eval_every=0, fraction_train=0.5)
        cfg.fleet.size = 6
        cfg.federation.client_num_cpus = 1.0
        info = train(cfg, tmp_path / "run", progress=False)
        assert info["status"] == "completed" and info["rounds_completed"] == 2 and info["failures_count"] == 0
        rows = (tmp_path / "run" / "rounds.csv").read_text().splitlines()[1:]
        assert [len(r.split(",")[-1].split()) for r in rows] == [3, 3]
    finally:
        _kill_cluster(temp)
        shutil.rmtree(temp, ignore_errors=True)
