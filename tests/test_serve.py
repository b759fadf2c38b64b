"""``fedcharge serve`` (an OCPP 2.0.1 / 2.1 CSMS) and ``fedcharge charge-point`` (simulated EVs), on 127.0.0.1.

The end-to-end tests start the CSMS as a user does (``fedcharge serve`` in its own process, stopped with SIGTERM)
and talk to it over real WebSockets: with fedcharge's simulator, and with charge points written here with the
``ocpp`` package as another vendor would write one.
"""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from fedcharge.serve.charge_points import ChargePointsError, hash_password, read_charge_points, verify_password
from fedcharge.serve.ev_session import SessionInputError, hour_index, soc_fraction
from fedcharge.serve.site import allocate_kw

BIN = Path(sys.executable).parent


# ----------------------------------------------------------------------------- the charge-point file
def test_the_charge_point_file_gives_ids_password_hashes_and_defaults_and_names_a_bad_line(tmp_path):
    h = hash_password("s3cret", iterations=1000)
    f = tmp_path / "cps.txt"
    f.write_text(f"# the garage\ncp-001 {h} capacity_kwh=60 departure=07:00\n\n  cp-002   # no password\n")
    cps = read_charge_points(f)
    assert list(cps) == ["cp-001", "cp-002"]
    assert cps["cp-001"].defaults == {"capacity_kwh": "60", "departure": "07:00"}
    assert cps["cp-001"].check_password("s3cret") and not cps["cp-001"].check_password("wrong")
    assert not cps["cp-001"].check_password(None) and cps["cp-002"].check_password(None)
    assert verify_password("s3cret", h) and not verify_password("s3cret", "md5$x$y$z")
    assert h.startswith("pbkdf2_sha256$1000$") and "s3cret" not in h
    assert hash_password("s3cret", iterations=1000) != h  # a fresh salt each time
    for text, fragment in [("cp-1\ncp-1\n", ":2: charge point 'cp-1' is listed twice"),
                           ("cp 1\n", ":1: '1': a default is KEY=VALUE"),
                           ("cp/1\n", ":1: 'cp/1' is not a charge point id"),
                           ("cp-1 colour=red\n", "KEY one of ev, user_type"),
                           ("# nothing\n", "lists no charge point")]:
        f.write_text(text)
        with pytest.raises(ChargePointsError, match=fragment):
            read_charge_points(f)
    with pytest.raises(ChargePointsError, match="cannot read"):
        read_charge_points(tmp_path / "missing.txt")


# ----------------------------------------------------------------------------- the site limit
def test_the_site_limit_serves_the_least_slack_first_and_discharges_give_room():
    # three EVs ask 11, 11 and 7 kW under a 20 kW limit; the one with the least slack is served first
    assert allocate_kw([11.0, 11.0, 7.0], [5.0, 1.0, 0.5], 20.0) == [2.0, 11.0, 7.0]
    # a discharge of 4 kW gives room: 24 kW of the 26 kW of charging asked fits under 20 kW
    got = allocate_kw([13.0, -4.0, 13.0], [3.0, 9.0, 2.0], 20.0)
    assert got == [11.0, -4.0, 13.0] and sum(got) == pytest.approx(20.0)
    assert allocate_kw([5.0, 5.0], [1.0, 2.0], None) == [5.0, 5.0]
    assert allocate_kw([5.0, 5.0], [1.0, 2.0], 20.0, fixed_kw=12.0) == [5.0, 3.0]  # 12 kW already held this hour
    assert allocate_kw([5.0], [1.0], 3.0, fixed_kw=12.0) == [0.0]  # none left: never a negative charge


# ----------------------------------------------------------------------------- inputs the session refuses
def test_a_chargers_values_the_session_cannot_use_are_one_line():
    index = pd.date_range("2017-01-01", periods=48, freq="h", tz="America/Los_Angeles")
    assert hour_index(index, "2017-01-01T10:30:00-08:00") == 10
    assert hour_index(index, "2017-01-01T18:59:59Z") == 10  # UTC, floored to the hour
    for bad, fragment in [("2016-12-31T10:00:00Z", "outside the price series"), ("not a time", "not an ISO 8601"),
                          ("2017-01-01T10:00:00", "no time zone")]:
        with pytest.raises(SessionInputError, match=fragment):
            hour_index(index, bad)
    assert soc_fraction(55) == 0.55
    for bad in (140, -1, "x", float("nan")):
        with pytest.raises(SessionInputError, match="SoC"):
            soc_fraction(bad)


# ----------------------------------------------------------------------------- end to end, over WebSockets
class Serve:
    """``fedcharge serve RUN --charge-points FILE --port P ...`` in its own process (log: ``tmp/serve.log``)."""

    def __init__(self, tmp: Path, run: Path, cps: Path, *args: str) -> None:
        from fedcharge.launch.runtime import QUIET_ENV
        from fedcharge.launch.supervisor import free_port, wait_port

        self.port, self.log_path = free_port(), tmp / "serve.log"
        self.log = self.log_path.open("w")
        env = dict(os.environ) | QUIET_ENV | {"COLUMNS": "200"}
        self.proc = subprocess.Popen([str(BIN / "fedcharge"), "serve", str(run), "--charge-points", str(cps),
                                      "--port", str(self.port), *args], stdout=self.log, stderr=subprocess.STDOUT,
                                     env=env, start_new_session=True)
        try:
            wait_port(self.port, self.proc, 90, "fedcharge serve", self.log_path)
        except BaseException:
            self.kill()
            raise
        self.url = f"ws://127.0.0.1:{self.port}"

    def text(self) -> str:
        return " ".join(self.log_path.read_text().split())

    def stop(self) -> float:
        """SIGTERM; the seconds it took to exit (code 0)."""
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(30)
        assert rc == 0, self.log_path.read_text()[-3000:]
        return time.monotonic() - t0

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)
        self.log.close()


def _db_rows(path: Path, sql: str) -> list[dict]:
    with sqlite3.connect(path) as db:
        cur = db.execute(sql)
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r)) for r in cur.fetchall()]


@pytest.mark.slow
def test_a_served_week_over_ocpp_2_1_equals_simulate_week(tiny_run, tmp_path):
    """Three simulated EVs (the run's user types) live simulate-week's week at OCPP 2.1 charge points of
    `fedcharge serve` with the run's policy: each hour's SoC, the CSMS's cost and reward of every plugged hour and
    each EV's week cost equal `simulate-week`'s to 1e-9; SIGTERM ends the CSMS within seconds."""
    import shutil

    from fedcharge.cli.common import run_config
    from fedcharge.evaluation.runs import build_controllers, load_run_prices
    from fedcharge.evaluation.week import simulate_week

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    cps = tmp_path / "cps.txt"
    cps.write_text("ev-0\nev-1\nev-2\n")
    srv = Serve(tmp_path, run, cps)
    try:
        sim = subprocess.run([str(BIN / "fedcharge"), "charge-point", str(run), "--charge-points", str(cps),
                              "--url", srv.url, "--ocpp", "2.1", "--out", str(tmp_path / "sim")],
                             capture_output=True, text=True, timeout=600)
        assert sim.returncode == 0, sim.stdout[-3000:] + sim.stderr[-3000:]
        took = srv.stop()
    finally:
        srv.kill()
    assert took < 10 and "stopped: every connection and the database closed" in srv.text()

    cfg = run_config(run, None)
    prices = load_run_prices(cfg)
    week = simulate_week(cfg, prices, build_controllers(["policy"], cfg, prices, run))
    ref = week.trace[week.trace.controller == "policy"].reset_index(drop=True)
    got = pd.read_csv(tmp_path / "sim" / "charge_point_trace.csv")
    assert len(got) == len(ref) and list(got["ev"]) == list(ref["ev"])
    assert list(got["timestamp"]) == list(ref["timestamp"])
    np.testing.assert_allclose(got["soc"], ref["soc"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(got["soc_end"], ref["soc_end"], rtol=0, atol=1e-9)
    assert (got["place"] == "driving").equals(ref["place"] == "driving")

    steps = pd.DataFrame(_db_rows(run / "serve.sqlite", "SELECT s.*, t.cp_id AS cp FROM steps s JOIN transactions t "
                                                         "USING (transaction_id) ORDER BY s.cp_id, s.hour"))
    steps["ev"] = steps["cp"].str[3:].astype(int)
    plugged = ref[ref.plugged]
    both = plugged.merge(steps, on=["ev", "timestamp"], suffixes=("", "_served"), validate="one_to_one")
    assert len(both) == len(plugged) == len(steps)
    for col in ("cost_usd", "reward", "soc_end", "energy_kwh"):
        np.testing.assert_allclose(both[f"{col}_served"], both[col], rtol=0, atol=1e-9, err_msg=col)
    assert (both["profile_status"] == "Accepted").all()
    assert (both["action_served"] < 0).any() or (both["action_served"] > 0).any()
    costs = week.costs[week.costs.controller == "policy"].set_index("ev")["cost_usd"]
    np.testing.assert_allclose(steps.groupby("ev")["cost_usd"].sum().sort_index(), costs.sort_index(), atol=1e-9)
    assert not _db_rows(run / "serve.sqlite", "SELECT * FROM flags")
