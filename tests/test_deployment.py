"""Deployment runtime: a real SuperLink and three SuperNodes on loopback, `flwr run`.

Starts ``flower-superlink --insecure`` and three ``flower-supernode --insecure --node-config
'agent-index=i ...'`` on free ports, runs 2 rounds with ``flwr run`` (``FLWR_HOME`` in a temp
dir), checks the saved global model is the mean of the three uploaded models, and ends every
process it started (process groups, then any descendant left).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fedcharge.federation.runtime import QUIET_ENV, _wait_port
from fedcharge.run import RunDir
from fedcharge.run.processes import alive, free_port, kill_tree

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _tiny_yaml(path: Path) -> Path:
    from fedcharge.config import Config

    cfg = Config()
    cfg.prices.model_days = 45
    cfg.sac.learning_starts = 8
    cfg.sac.batch_size = 8
    cfg.sac.buffer_size = 2000
    cfg.federation.num_rounds = 2
    cfg.federation.eval_every = 0
    path.write_text(cfg.to_yaml())
    return path


@pytest.mark.slow
def test_superlink_and_three_supernodes_on_loopback(tmp_path):
    env = dict(os.environ)
    env.update(QUIET_ENV)
    env["FLWR_HOME"] = str(tmp_path / "flwr-home")
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    (tmp_path / "flwr-home").mkdir()
    http = free_port()  # Flower 1.42: Control, Fleet and Runtime APIs share one HTTP port
    out = tmp_path / "run"
    cfg_path = _tiny_yaml(tmp_path / "tiny.yaml")
    procs: list[subprocess.Popen] = []
    logs = []

    def start(name: str, cmd: list[str]) -> subprocess.Popen:
        f = (tmp_path / f"{name}.log").open("w")
        logs.append(f)
        p = subprocess.Popen(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True, cwd=tmp_path)
        procs.append(p)
        return p

    all_pids: list[int] = []
    try:
        link = start("superlink", [
            str(BIN / "flower-superlink"), "--insecure", "--host", "127.0.0.1", "--port", str(http),
            "--database", str(tmp_path / "superlink.db"), "--disable-runtime-dependency-installation"])
        _wait_port(http, link, 60, tmp_path / "superlink.log")
        for i in range(3):
            start(f"supernode{i}", [
                str(BIN / "flower-supernode"), "--insecure", "--superlink", f"127.0.0.1:{http}",
                "--port", str(free_port()),
                "--node-config", f'agent-index={i} state-dir="{tmp_path / f"node{i}"}"'])
        (tmp_path / "flwr-home" / "config.toml").write_text(
            f'[superlink]\ndefault = "loopback"\n\n[superlink.loopback]\naddress = "127.0.0.1:{http}"\ninsecure = true\n')
        rc = f'config-path="{cfg_path}" out-dir="{out}" num-server-rounds=2'
        res = subprocess.run([str(BIN / "flwr"), "run", str(REPO), "loopback", "--stream", "--run-config", rc],
                             env=env, cwd=tmp_path, capture_output=True, text=True, timeout=400)
        assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
        run = json.loads((out / "run.json").read_text())
        assert run["status"] == "completed" and run["rounds_completed"] == 2, run
        # each node kept its state in its own node-local directory
        for i in range(3):
            assert list((tmp_path / f"node{i}").glob(f"agent_{i}_r0002.pt"))
        g = RunDir(out).load_weights("global", round=2)
        ups = [RunDir(out).load_weights(i) for i in range(3)]
        assert set(g) == set(ups[0])
        for k in g:
            np.testing.assert_allclose(g[k], (ups[0][k] + ups[1][k] + ups[2][k]) / 3, rtol=1e-5, atol=1e-6)
        assert not all(np.array_equal(ups[0][k], ups[1][k]) for k in g), "agents trained differently"
    finally:
        for p in procs:
            all_pids += [p.pid]
        for p in reversed(procs):
            kill_tree(p)
        for f in logs:
            f.close()
    left = [p for p in all_pids if alive(p)]
    assert not left, f"processes left running: {left}"
