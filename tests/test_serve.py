"""``fedcharge serve`` (an OCPP 2.0.1 / 2.1 CSMS) and ``fedcharge charge-point`` (simulated EVs), on 127.0.0.1.

The end-to-end tests start the CSMS as a user does (``fedcharge serve`` in its own process, stopped with SIGTERM)
and talk to it over real WebSockets: with fedcharge's simulator, and with charge points written here with the
``ocpp`` package as another vendor would write one.
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
import urllib.request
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


def _series_csv(path: Path, index: pd.DatetimeIndex, prices) -> Path:
    pd.DataFrame({"time": [t.isoformat() for t in index], "price_usd_per_mwh": prices}).to_csv(path, index=False)
    return path


def test_a_price_file_is_read_again_when_it_changes_and_hours_after_it_take_the_last_price(tmp_path, caplog):
    """--prices FILE: an hour is a position from the file's first hour, also after its last (a departure beyond
    what the operator has published); those hours take the last known price until a refreshed file says them. A
    refreshed file that moved its first hour, or that cannot be read, is refused and the prices held are kept."""
    from fedcharge.config import PricesConfig
    from fedcharge.prices import load_prices
    from fedcharge.serve.price_feed import PriceFeed

    caplog.set_level("INFO", logger="fedcharge.serve")
    index = pd.date_range("2026-03-07", periods=48, freq="h", tz="America/Los_Angeles")  # DST starts 03-08
    f = _series_csv(tmp_path / "live.csv", index, np.arange(48.0) + 10.0)

    def load(path):
        return load_prices(PricesConfig(source="caiso", path=path))

    feed = PriceFeed(load(f), f, load)
    assert feed.known_h == 48 and feed.hour("2026-03-07T08:30:00Z") == 0  # 00:30 PST
    assert feed.hour("2026-03-08T11:00:00Z") == 27  # 04:00 PDT: 27 real hours after the first (one clock hour gone)
    assert feed.time(27).isoformat() == "2026-03-08T04:00:00-07:00"
    assert feed.hour(feed.time(60)) == 60 and feed.time(60) > index[-1]  # after the file's last hour
    assert feed.window(45, 51).tolist() == [55.0, 56.0, 57.0, 57.0, 57.0, 57.0]  # the last known price after it
    with pytest.raises(SessionInputError, match="before the prices' first hour"):
        feed.hour("2026-03-07T07:59:00Z")
    assert not feed.refresh()  # unchanged
    time.sleep(0.01)
    more = pd.date_range(index[0], periods=50, freq="h")
    _series_csv(f, more, np.r_[np.arange(46.0) + 10.0, [99.0, 98.0, 97.0, 96.0]])  # two revised, two added
    assert feed.refresh() and feed.known_h == 50 and feed.window(45, 51).tolist() == [55, 99, 98, 97, 96, 96]
    assert "read again: 50 hours" in caplog.text and "(+2 hours, 2 revised)" in caplog.text
    time.sleep(0.01)
    _series_csv(f, more[1:], np.zeros(49))  # the first hour moved
    assert not feed.refresh() and feed.known_h == 50 and feed.window(46, 47).tolist() == [99.0]
    assert "a refreshed file keeps its first hour" in caplog.text
    time.sleep(0.01)
    f.write_text("time,price_usd_per_mwh\n2026-03-07T00:00:00-08:00,not a number\n")
    assert not feed.refresh() and feed.known_h == 50 and "not read again" in caplog.text


# ----------------------------------------------------------------------------- end to end, over WebSockets
class Serve:
    """``fedcharge serve RUN --charge-points FILE --port P ...`` in its own process (log: ``tmp/serve.log``)."""

    def __init__(self, tmp: Path, run: Path, cps: Path, *args: str) -> None:
        from fedcharge.launch.runtime import QUIET_ENV
        from fedcharge.launch.supervisor import free_port, wait_port

        self.port = int(args[args.index("--port") + 1]) if "--port" in args else free_port()
        args = tuple(a for i, a in enumerate(args) if "--port" not in args[max(i - 1, 0):i + 1])
        self.log_path = tmp / "serve.log"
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
    txs = _db_rows(run / "serve.sqlite", "SELECT * FROM transactions")
    assert len(txs) == int(week.costs[week.costs.controller == "policy"]["sessions"].sum())
    assert all(t["status"] == "ended" and json.loads(t["defaults_used"]) == [] for t in txs)  # all said over OCPP


def _plug_in_hour(run: Path, controller: str = "threshold", price: str = "high") -> tuple[pd.DatetimeIndex, int]:
    """The price series of ``run`` and an hour on an evaluation day at or above the threshold rule's high price
    (``price='high'``), with a day of history before it and 13 hours after it."""
    from fedcharge.cli.common import run_config
    from fedcharge.evaluation.controllers import make_reference_controller
    from fedcharge.evaluation.runs import load_run_prices

    cfg = run_config(run, None)
    prices = load_run_prices(cfg)
    high = make_reference_controller("threshold", cfg, prices).high
    p, index = prices.prices_usd_per_mwh, prices.series.index
    ok = [h for h in range(48, len(p) - 14) if not prices.is_train[h] and (p[h] >= high) == (price == "high")]
    return index, ok[0]


async def _foreign_charge_point(url: str, cp_id: str, version: str, script, password: str | None = None,
                                ssl_context=None):
    """A charge point written with the ``ocpp`` package (not fedcharge's): it boots, runs ``script(cp, got)``
    (``got``: a queue of the SetChargingProfile requests it accepted) and closes."""
    from ocpp.routing import on
    from websockets.asyncio.client import connect

    if version == "2.1":
        from ocpp.v21 import ChargePoint, call, call_result
    else:
        from ocpp.v201 import ChargePoint, call, call_result
    got: asyncio.Queue = asyncio.Queue()

    class Vendor(ChargePoint):
        @on("SetChargingProfile")
        def on_profile(self, evse_id, charging_profile, **_):
            got.put_nowait(charging_profile)
            return call_result.SetChargingProfile(status="Accepted")

    headers = {} if password is None else {
        "Authorization": "Basic " + base64.b64encode(f"{cp_id}:{password}".encode()).decode()}
    async with connect(f"{url}/{cp_id}", subprotocols=[f"ocpp{version}"], additional_headers=headers,
                       ssl=ssl_context) as ws:
        assert ws.subprotocol == f"ocpp{version}"
        cp = Vendor(cp_id, ws)
        task = asyncio.ensure_future(cp.start())
        try:
            boot = await cp.call(call.BootNotification(charging_station={"model": "X1", "vendor_name": "Other"},
                                                       reason="PowerUp"))
            assert boot.status == "Accepted"
            return await script(cp, call, got, ws)
        finally:
            task.cancel()


def _soc(ts: str, percent: float) -> list[dict]:
    return [{"timestamp": ts, "sampled_value": [{"value": percent, "measurand": "SoC",
                                                 "unit_of_measure": {"unit": "Percent"}}]}]


@pytest.mark.slow
def test_an_ocpp_2_0_1_charge_point_of_another_vendor_gets_its_profile_and_every_bad_input_a_call_error(
        tiny_run, tmp_path):
    """`fedcharge serve` with a trained policy and an OCPP 2.0.1 charge point written with the `ocpp` package:
    BootNotification, TransactionEvent Started with a SoC, NotifyEVChargingNeeds -> a SetChargingProfile (TxProfile,
    W, the plug-in hour) within seconds. Then each bad input gets its CallError and the connection stays up: an
    unknown transaction, a SoC of 140 %, a departure before the plug-in, a frame that is not OCPP, an action the
    CSMS does not implement. An unknown id and a wrong password are refused at the handshake."""
    from ocpp.exceptions import OCPPError
    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidStatus

    h = hash_password("pw-7", iterations=1000)
    cps = tmp_path / "cps.txt"
    cps.write_text(f"wallbox-7 {h}\n")
    index, h0 = _plug_in_hour(tiny_run)
    ts, dep = index[h0].isoformat(), index[h0 + 12].isoformat()

    async def script(cp, call, got, ws):
        t0 = time.monotonic()
        await cp.call(call.TransactionEvent(event_type="Started", timestamp=ts, trigger_reason="CablePluggedIn",
                                            seq_no=0, transaction_info={"transaction_id": "tx-1"},
                                            evse={"id": 1, "connector_id": 1}, meter_value=_soc(ts, 40.0)))
        await cp.call(call.NotifyEVChargingNeeds(evse_id=1, charging_needs={
            "requested_energy_transfer": "AC_three_phase", "departure_time": dep, "ac_charging_parameters": {
                "energy_amount": 24000, "ev_min_current": 6, "ev_max_current": 32, "ev_max_voltage": 400}}))
        profile = await asyncio.wait_for(got.get(), 10)
        latency = time.monotonic() - t0
        page = {}
        for path in ("/status.json", "/"):  # the operator's view, plain HTTP on the same port
            with await asyncio.to_thread(urllib.request.urlopen, f"http://127.0.0.1:{port}{path}", timeout=10) as r:
                page[path] = (r.headers["Content-Type"], r.read().decode())
        await cp.call(call.TransactionEvent(  # later in the hour: the charger draws 11 kW whatever its profile says
            event_type="Updated", timestamp=index[h0].replace(minute=30).isoformat(),
            trigger_reason="MeterValuePeriodic", seq_no=1, transaction_info={"transaction_id": "tx-1"},
            meter_value=[{"timestamp": index[h0].replace(minute=30).isoformat(), "sampled_value": [
                {"value": 11000.0 + limit_w(profile), "measurand": "Power.Active.Import",
                 "unit_of_measure": {"unit": "W"}}]}]))
        errors = {}
        for name, payload in [
            ("unknown transaction", call.TransactionEvent(
                event_type="Updated", timestamp=ts, trigger_reason="MeterValuePeriodic", seq_no=1,
                transaction_info={"transaction_id": "nope"}, meter_value=_soc(ts, 41.0))),
            ("SoC 140 %", call.TransactionEvent(
                event_type="Updated", timestamp=ts, trigger_reason="MeterValuePeriodic", seq_no=2,
                transaction_info={"transaction_id": "tx-1"}, meter_value=_soc(ts, 140.0))),
        ]:
            with pytest.raises(OCPPError) as exc:
                await cp.call(payload, suppress=False)
            errors[name] = (type(exc.value).__name__, str(exc.value))
        await cp.call(call.TransactionEvent(event_type="Started", timestamp=ts, trigger_reason="CablePluggedIn",
                                            seq_no=3, transaction_info={"transaction_id": "tx-2"},
                                            evse={"id": 2, "connector_id": 1}, meter_value=_soc(ts, 50.0)))
        with pytest.raises(OCPPError) as exc:
            await cp.call(call.NotifyEVChargingNeeds(evse_id=2, charging_needs={
                "requested_energy_transfer": "AC_three_phase", "departure_time": index[h0 - 3].isoformat()}),
                suppress=False)
        errors["departure before the plug-in"] = (type(exc.value).__name__, str(exc.value))
        raw = {}
        for name, frame in [("not OCPP", "this is not json"), ("unknown action", '[2, "u-9", "FlyToTheMoon", {}]')]:
            await ws.send(frame)
            raw[name] = await asyncio.wait_for(cp._response_queue.get(), 10)  # the CallError the CSMS answers
        await asyncio.sleep(1.5)  # tx-2's grace (--grace-s 1) passes without a departure it can use
        beat = await cp.call(call.Heartbeat())  # still connected
        return profile, latency, errors, raw, beat, page

    srv = Serve(tmp_path, tiny_run, cps, "--db", str(tmp_path / "serve.sqlite"), "--grace-s", "1")
    port = srv.port
    try:
        profile, latency, errors, raw, beat, page = asyncio.run(
            _foreign_charge_point(srv.url, "wallbox-7", "2.0.1", script, password="pw-7"))

        async def refused(cp_id: str, password: str | None) -> int:
            headers = {} if password is None else {
                "Authorization": "Basic " + base64.b64encode(f"{cp_id}:{password}".encode()).decode()}
            with pytest.raises(InvalidStatus) as exc:
                async with connect(f"{srv.url}/{cp_id}", subprotocols=["ocpp2.0.1"], additional_headers=headers):
                    pass
            return exc.value.response.status_code

        codes = [asyncio.run(refused("intruder", None)), asyncio.run(refused("wallbox-7", "guess")),
                 asyncio.run(refused("wallbox-7", None))]
        srv.stop()
    finally:
        srv.kill()
    sched = profile["charging_schedule"][0]
    assert profile["charging_profile_purpose"] == "TxProfile" and profile["transaction_id"] == "tx-1"
    assert sched["charging_rate_unit"] == "W" and sched["duration"] == 3600
    assert hour_index(index, sched["start_schedule"]) == h0
    limit = sched["charging_schedule_period"][0]["limit"]
    assert 0.0 <= limit <= 1000 * 0.2 * 60.0 + 1e-6 and latency < 5.0, (limit, latency)
    assert errors["unknown transaction"][0] == "PropertyConstraintViolationError"
    assert "transaction nope is not open" in errors["unknown transaction"][1]
    assert "SoC 140 % is outside 0 .. 100 %" in errors["SoC 140 %"][1]
    assert "is not after the plug-in hour" in errors["departure before the plug-in"][1]
    assert raw["not OCPP"].error_code == "FormatViolation" and raw["not OCPP"].unique_id == "-1"
    assert raw["unknown action"].error_code in ("NotImplemented", "NotSupported")
    assert raw["unknown action"].unique_id == "u-9"
    assert beat.current_time
    assert codes == [404, 401, 401]
    kind, text = page["/status.json"]
    st = json.loads(text)
    assert kind == "application/json" and st["hour"] == index[h0].isoformat() and st["controller"] == "policy"
    (point,) = st["charge_points"]
    assert point["id"] == "wallbox-7" and point["connected"] and point["ocpp"] == "2.0.1"
    sess = point["session"]
    assert sess["transaction_id"] == "tx-1" and sess["soc"] == 0.4 and sess["departure"] == dep
    assert sess["setpoint_kw"] == pytest.approx(limit / 1000.0) and st["site"] == {"power_kw": sess["setpoint_kw"],
                                                                                      "limit_kw": None}
    assert st["today"]["cost_usd"] == pytest.approx(sess["cost_usd"])
    assert st["today"]["uncontrolled_cost_usd"] == pytest.approx(sess["uncontrolled_cost_usd"]) != 0.0
    kind, html = page["/"]
    assert kind.startswith("text/html") and "<td>wallbox-7</td>" in html and "40.0 %" in html
    log = srv.text()
    assert "refused /intruder: charge point 'intruder' is not in the charge-point file" in log
    assert "wallbox-7: refused: SoC 140 % is outside 0 .. 100 %" in log
    steps = _db_rows(tmp_path / "serve.sqlite", "SELECT * FROM steps")
    assert [(s["transaction_id"], s["hour"], s["profile_status"]) for s in steps] == [("tx-1", h0, "Accepted")]
    tx = _db_rows(tmp_path / "serve.sqlite", "SELECT * FROM transactions WHERE transaction_id = 'tx-1'")[0]
    assert tx["soc_arrival"] == 0.4 and tx["departure_h"] == h0 + 12
    assert tx["soc_departure"] == pytest.approx(0.4 + 24.0 / 60.0)  # the energy wanted over the battery
    assert "anxious time" in tx["defaults_used"] and "d2=" in tx["defaults_used"]
    flags = _db_rows(tmp_path / "serve.sqlite", "SELECT * FROM flags")
    assert [f["transaction_id"] for f in flags] == ["tx-1", "tx-2"], flags
    assert "does not follow the setpoint" in flags[0]["why"]
    assert "not controlled yet: no departure: neither NotifyEVChargingNeeds nor a departure= default" in flags[1]["why"]


def test_a_profile_send_starts_at_once_and_goes_on_as_a_task_that_can_be_cancelled():
    """The CSMS starts each profile's send eagerly: the frame leaves before the loop runs the chargers' messages
    already waiting; the rest (waiting for the charger's answer) goes on as a task, whose answer, error or
    cancellation is the coroutine's own."""
    from fedcharge.serve.csms import _started

    async def main():
        sent, answers, lock = [], asyncio.Queue(), asyncio.Lock()

        async def send(i):
            async with lock:  # as the ocpp package's call: one call at a time, then wait for the answer
                sent.append(i)
                return await asyncio.wait_for(answers.get(), 5)

        first = asyncio.ensure_future(_started(send(1)))
        second = asyncio.ensure_future(_started(send(2)))  # waits for the lock
        at_once = list(sent)
        answers.put_nowait("Accepted")
        got = await first
        await asyncio.sleep(0)
        second.cancel()
        with pytest.raises(asyncio.CancelledError):
            await second

        async def fails():
            await asyncio.sleep(0)
            raise ConnectionError("gone")

        with pytest.raises(ConnectionError, match="gone"):
            await asyncio.ensure_future(_started(fails()))
        return at_once, got, sent, lock.locked()

    at_once, got, sent, locked = asyncio.run(main())
    assert at_once == [1] and got == "Accepted" and sent == [1, 2] and not locked


def test_a_charge_point_retries_a_csms_going_down_and_not_a_refused_password():
    """On 127.0.0.1: a CSMS going down accepts the charger's TCP connection and closes it before the handshake's
    answer (twice), then one serves it: the charger retries until it is in. A CSMS that answers 401 (a wrong
    password) is not retried: the refusal is raised at once."""
    from websockets.asyncio.server import serve
    from websockets.exceptions import InvalidStatus

    from fedcharge.serve.simulator import open_connection

    async def main():
        closed = []

        async def going_down(reader, writer):  # reads the handshake, answers nothing, closes
            await reader.readuntil(b"\r\n\r\n")
            closed.append(time.monotonic())
            writer.close()

        async def handler(ws):
            await ws.send("hello " + ws.request.path)

        def refuse(connection, request):
            return connection.respond(401, "wrong password\n")

        down = await asyncio.start_server(going_down, "127.0.0.1", 0)
        port = down.sockets[0].getsockname()[1]

        async def restart():  # after two closed handshakes the CSMS is back on the same port
            while len(closed) < 2:
                await asyncio.sleep(0.01)
            down.close()
            await down.wait_closed()
            return await serve(handler, "127.0.0.1", port, subprotocols=["ocpp2.1"])

        back = asyncio.ensure_future(restart())
        t0 = time.monotonic()
        ws = await open_connection(f"ws://127.0.0.1:{port}/ev-0", "ocpp2.1", {}, timeout_s=20)
        got, waited = await ws.recv(), time.monotonic() - t0
        await ws.close()
        server = await back
        server.close()
        async with serve(handler, "127.0.0.1", 0, subprotocols=["ocpp2.1"], process_request=refuse) as refusing:
            port2 = refusing.sockets[0].getsockname()[1]
            t1 = time.monotonic()
            with pytest.raises(InvalidStatus, match="401"):
                await open_connection(f"ws://127.0.0.1:{port2}/ev-0", "ocpp2.1", {}, timeout_s=20)
            refused_after = time.monotonic() - t1
        return len(closed), got, waited, refused_after

    n_closed, got, waited, refused_after = asyncio.run(main())
    assert n_closed == 2 and got == "hello /ev-0"
    assert 0.9 < waited < 10  # two retries, 0.5 s apart
    assert refused_after < 2


def test_the_profile_the_csms_sends_is_valid_ocpp_on_both_versions():
    """SetChargingProfile is built by the CSMS and sent without the ocpp package's schema check (it costs more
    than the rest of a control step): the schema of each version accepts it, a discharge and a charge."""
    from ocpp.charge_point import remove_nones, serialize_as_dict, snake_to_camel_case
    from ocpp.messages import Call, _validate_payload

    from fedcharge.serve.csms import set_charging_profile

    for version, watts in [("2.1", -7200.5), ("2.1", 11000.0), ("2.0.1", 0.0), ("2.0.1", 3333.25)]:
        payload = set_charging_profile(version, 2, 17, "tx-9", "2017-01-02T08:00:00-08:00", watts)
        call = Call(unique_id="1", action="SetChargingProfile",
                    payload=remove_nones(snake_to_camel_case(serialize_as_dict(payload))))
        _validate_payload(call, version)  # raises on a payload OCPP's schema refuses
        period = call.payload["chargingProfile"]["chargingSchedule"][0]["chargingSchedulePeriod"][0]
        assert period == ({"startPeriod": 0, "operationMode": "CentralSetpoint", "setpoint": watts} if version == "2.1"
                          else {"startPeriod": 0, "limit": watts})
        assert call.payload["evseId"] == 2 and call.payload["chargingProfile"]["transactionId"] == "tx-9"
    bad = Call(unique_id="1", action="SetChargingProfile", payload={"evseId": 2, "chargingProfile": {"id": 1}})
    with pytest.raises(Exception, match="required"):
        _validate_payload(bad, "2.1")



@pytest.mark.slow
def test_serve_prices_with_the_operators_file_and_takes_each_refresh(tiny_run, tmp_path):
    """`fedcharge serve --prices FILE`: the file ends at the plug-in hour, so the next hour is priced at its last
    price (and the log says so); the operator then adds hours with a price of 777 $/MWh for the hour after, and the
    CSMS, having read the file again, charges that hour at 777."""
    from fedcharge.cli.common import run_config
    from fedcharge.evaluation.runs import load_run_prices

    prices = load_run_prices(run_config(tiny_run, None))
    index, h0 = _plug_in_hour(tiny_run)
    p = prices.prices_usd_per_mwh
    live = _series_csv(tmp_path / "live.csv", index[: h0 + 1], p[: h0 + 1])
    cps = tmp_path / "cps.txt"
    cps.write_text("cp-p\n")

    async def script(cp, call, got, ws):
        await cp.call(call.TransactionEvent(event_type="Started", timestamp=index[h0].isoformat(),
                                            trigger_reason="CablePluggedIn", seq_no=0,
                                            transaction_info={"transaction_id": "tx-p"},
                                            evse={"id": 1, "connector_id": 1},
                                            meter_value=_soc(index[h0].isoformat(), 30)))
        await cp.call(call.NotifyEVChargingNeeds(evse_id=1, charging_needs={
            "requested_energy_transfer": "AC_BPT", "departure_time": index[h0 + 6].isoformat(),
            "v2x_charging_parameters": {"target_soc": 80}}))
        hours = [await asyncio.wait_for(got.get(), 10)]
        for k in (1, 2):
            if k == 2:  # the operator publishes more hours
                q = p[: h0 + 4].copy()
                q[h0 + 2] = 777.0
                _series_csv(live, index[: h0 + 4], q)
                await asyncio.sleep(3.0)  # the CSMS looks every 2 s
            ts = index[h0 + k].isoformat()
            await cp.call(call.TransactionEvent(event_type="Updated", timestamp=ts, trigger_reason="MeterValuePeriodic",
                                                seq_no=k, transaction_info={"transaction_id": "tx-p"},
                                                meter_value=_soc(ts, 40)))
            hours.append(await asyncio.wait_for(got.get(), 10))
        return hours

    srv = Serve(tmp_path, tiny_run, cps, "--db", str(tmp_path / "serve.sqlite"), "--prices", str(live))
    try:
        got = asyncio.run(_foreign_charge_point(srv.url, "cp-p", "2.1", script))
        srv.stop()
    finally:
        srv.kill()
    assert [hour_index(index, g["charging_schedule"][0]["start_schedule"]) for g in got] == [h0, h0 + 1, h0 + 2]
    steps = _db_rows(tmp_path / "serve.sqlite", "SELECT * FROM steps ORDER BY k")
    assert [r["price_usd_per_mwh"] for r in steps] == [p[h0], p[h0], 777.0]
    log = srv.text()
    assert "has no price yet" in log and "read again: " in log and "(+3 hours, 0 revised)" in log

@pytest.mark.slow
def test_a_charger_that_says_only_its_plug_in_runs_on_the_files_defaults_and_the_csms_clock(tiny_run, tmp_path):
    """An OCPP 2.0.1 charger that sends TransactionEvent Started with no SoC, no charging needs and no reading
    after: its line's soc= and departure= are used once the grace (0.3 s) passes, and with `--speed 3600` the
    CSMS's own clock (an hour a second) steps it each hour: profiles for the plug-in hour and the two after."""
    index, h0 = _plug_in_hour(tiny_run)
    ts = index[h0].isoformat()
    leave = (index[h0] + pd.Timedelta(hours=10)).strftime("%H:%M")
    cps = tmp_path / "cps.txt"
    cps.write_text(f"dumb-1 soc=0.3 departure={leave}\n")

    async def script(cp, call, got, ws):
        t0 = time.monotonic()
        await cp.call(call.TransactionEvent(event_type="Started", timestamp=ts, trigger_reason="CablePluggedIn",
                                            seq_no=0, transaction_info={"transaction_id": "tx-d"},
                                            evse={"id": 1, "connector_id": 1}))
        hours = []
        for _ in range(3):
            p = await asyncio.wait_for(got.get(), 10)
            hours.append((hour_index(index, p["charging_schedule"][0]["start_schedule"]), time.monotonic() - t0))
        return hours

    srv = Serve(tmp_path, tiny_run, cps, "--db", str(tmp_path / "serve.sqlite"), "--speed", "3600",
                "--grace-s", "0.3")
    try:
        hours = asyncio.run(_foreign_charge_point(srv.url, "dumb-1", "2.0.1", script))
        srv.stop()
    finally:
        srv.kill()
    assert [h for h, _ in hours] == [h0, h0 + 1, h0 + 2], hours
    assert 0.25 <= hours[0][1] and 0.8 <= hours[2][1] - hours[1][1] <= 5.0, hours  # the grace; an hour a second
    tx = _db_rows(tmp_path / "serve.sqlite", "SELECT * FROM transactions")[0]
    assert tx["soc_arrival"] == 0.3 and tx["departure_h"] == h0 + 10
    assert "soc=0.3 (the charge-point file)" in tx["defaults_used"]
    assert f"departure={leave} (the charge-point file)" in tx["defaults_used"]
    steps = _db_rows(tmp_path / "serve.sqlite", "SELECT * FROM steps ORDER BY k")
    assert [r["hour"] for r in steps][:3] == [h0, h0 + 1, h0 + 2] and steps[0]["soc"] == 0.3
    assert "uses defaults: soc=0.3" in srv.text()


def limit_w(profile: dict) -> float:
    return float(profile["charging_schedule"][0]["charging_schedule_period"][0]["limit"])


@pytest.mark.slow
def test_an_ocpp_2_1_charge_point_discharges_on_a_signed_setpoint_and_2_0_1_gets_a_limit_of_0(tiny_run, tmp_path):
    """The threshold rule in control, an EV plugged in at a high price with SoC 90 % wanting 50 %: its OCPP 2.1
    charge point gets a CentralSetpoint period with a negative setpoint (V2G discharge); the same EV on an OCPP
    2.0.1 charge point gets a limit of 0 W, and the CSMS logs that 2.0.1 cannot express the discharge."""
    cps = tmp_path / "cps.txt"
    cps.write_text("v2x-21\nac-201\n")
    index, h0 = _plug_in_hour(tiny_run)
    ts, dep = index[h0].isoformat(), index[h0 + 10].isoformat()

    async def script(cp, call, got, ws):
        await cp.call(call.TransactionEvent(event_type="Started", timestamp=ts, trigger_reason="CablePluggedIn",
                                            seq_no=0, transaction_info={"transaction_id": f"tx-{cp.id}"},
                                            evse={"id": 1, "connector_id": 1}, meter_value=_soc(ts, 90.0)))
        needs = {"requested_energy_transfer": "AC_three_phase", "departure_time": dep}
        if cp._ocpp_version == "2.1":
            needs = {"requested_energy_transfer": "AC_BPT", "departure_time": dep,
                     "v2x_charging_parameters": {"target_soc": 50}}
        else:
            needs["ac_charging_parameters"] = {"energy_amount": 0, "ev_min_current": 6, "ev_max_current": 32,
                                               "ev_max_voltage": 400}
        await cp.call(call.NotifyEVChargingNeeds(evse_id=1, charging_needs=needs))
        return await asyncio.wait_for(got.get(), 10)

    srv = Serve(tmp_path, tiny_run, cps, "--controller", "threshold", "--db", str(tmp_path / "serve.sqlite"))
    try:
        p21 = asyncio.run(_foreign_charge_point(srv.url, "v2x-21", "2.1", script))
        p201 = asyncio.run(_foreign_charge_point(srv.url, "ac-201", "2.0.1", script))
        srv.stop()
    finally:
        srv.kill()
    period21 = p21["charging_schedule"][0]["charging_schedule_period"][0]
    assert period21["operation_mode"] == "CentralSetpoint" and period21["setpoint"] < -1000.0, period21
    assert p201["charging_schedule"][0]["charging_schedule_period"][0]["limit"] == 0.0
    steps = {s["cp_id"]: s for s in _db_rows(tmp_path / "serve.sqlite", "SELECT * FROM steps")}
    assert steps["v2x-21"]["setpoint_w"] == pytest.approx(period21["setpoint"]) and steps["v2x-21"]["soc_end"] < 0.9
    assert steps["ac-201"]["setpoint_w"] < 0 and steps["ac-201"]["sent_w"] == 0.0
    assert "OCPP 2.0.1 cannot express a discharge: limit 0 W" in srv.text()


@pytest.mark.slow
def test_the_site_limit_holds_every_hour_of_a_served_week_with_more_demand_than_it(tiny_run, tmp_path):
    """Three simulated EVs charging at full power (uncontrolled: up to 12 kW each) under a 15 kW site limit: in
    every hour of the week the setpoints add up to at most 15 kW, and the limit binds in some hours, where an EV
    is scaled down below what it asked for (who first: test_the_site_limit_serves_the_least_slack_first...)."""
    cps = tmp_path / "cps.txt"
    cps.write_text("a\nb\nc\n")
    srv = Serve(tmp_path, tiny_run, cps, "--controller", "uncontrolled", "--site-limit-kw", "15",
                "--db", str(tmp_path / "serve.sqlite"))
    try:
        sim = subprocess.run([str(BIN / "fedcharge"), "charge-point", str(tiny_run), "--charge-points", str(cps),
                              "--url", srv.url, "--ocpp", "2.1"], capture_output=True, text=True, timeout=600)
        assert sim.returncode == 0, sim.stdout[-3000:] + sim.stderr[-3000:]
        srv.stop()
    finally:
        srv.kill()
    steps = pd.DataFrame(_db_rows(tmp_path / "serve.sqlite", "SELECT * FROM steps"))
    per_hour = steps.groupby("hour")["setpoint_w"].sum()
    assert per_hour.max() <= 15000.0 + 1e-6, per_hour.max()
    binding = per_hour[per_hour > 15000.0 - 1e-6].index
    asked_more = steps.groupby("hour").apply(lambda g: (g["action_requested"] * 60.0).clip(lower=0).sum() > 15.0)
    assert len(binding) >= 3 and asked_more[binding].all(), (len(binding), per_hour.describe())
    cut = steps[steps.hour.isin(binding) & (steps.setpoint_w < steps.action_requested * 60000.0 - 1e-6)]
    assert len(cut) >= 1  # someone was scaled down


@pytest.mark.slow
def test_a_csms_killed_mid_week_resumes_every_open_transaction_and_the_week_is_unchanged(tiny_run, tmp_path):
    """The MPC in control, three simulated EVs at --speed 20000 (0.18 s an hour): the CSMS is SIGKILLed mid-week
    and started again on the same database; it resumes the open transactions, the EVs reconnect and carry on, and
    the week's SoC trace, each hour's cost and each EV's week cost still equal `simulate-week`'s to 1e-9, with no
    hour stepped twice."""
    import shutil

    from fedcharge.cli.common import run_config
    from fedcharge.evaluation.runs import build_controllers, load_run_prices
    from fedcharge.evaluation.week import simulate_week

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    cps = tmp_path / "cps.txt"
    cps.write_text("ev-0\nev-1\nev-2\n")
    first = Serve(tmp_path, run, cps, "--controller", "mpc")
    second = None
    sim = subprocess.Popen([str(BIN / "fedcharge"), "charge-point", str(run), "--charge-points", str(cps),
                            "--url", first.url, "--speed", "20000", "--out", str(tmp_path / "sim")],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        while len(_db_rows(run / "serve.sqlite", "SELECT hour FROM steps")) < 40:  # well into the week
            assert sim.poll() is None and time.monotonic() < deadline, sim.stdout.read() if sim.stdout else ""
            time.sleep(0.05)
        os.killpg(first.proc.pid, signal.SIGKILL)
        first.proc.wait(10)
        before = len(_db_rows(run / "serve.sqlite", "SELECT hour FROM steps"))
        tmp2 = tmp_path / "second"
        tmp2.mkdir()
        second = Serve(tmp2, run, cps, "--controller", "mpc", "--port", str(first.port))
        out, _ = sim.communicate(timeout=600)
        assert sim.returncode == 0, out[-3000:]
        second.stop()
    finally:
        if sim.poll() is None:
            sim.kill()
        first.kill()
        if second is not None:
            second.kill()
    assert "resumed" in second.text() and "open transactions" in second.text(), second.text()[-2000:]
    assert "reconnecting" in out

    cfg = run_config(run, None)
    prices = load_run_prices(cfg)
    week = simulate_week(cfg, prices, build_controllers(["mpc"], cfg, prices, run))
    ref = week.trace[week.trace.controller == "mpc"].reset_index(drop=True)
    got = pd.read_csv(tmp_path / "sim" / "charge_point_trace.csv")
    assert list(got["timestamp"]) == list(ref["timestamp"])
    np.testing.assert_allclose(got["soc_end"], ref["soc_end"], rtol=0, atol=1e-9)
    steps = pd.DataFrame(_db_rows(run / "serve.sqlite", "SELECT s.*, t.cp_id AS cp FROM steps s JOIN transactions t "
                                                         "USING (transaction_id)"))
    assert len(steps) > before and not steps.duplicated(["cp", "hour"]).any()
    steps["ev"] = steps["cp"].str[3:].astype(int)
    both = ref[ref.plugged].merge(steps, on=["ev", "timestamp"], suffixes=("", "_served"), validate="one_to_one")
    assert len(both) == int(ref.plugged.sum())
    np.testing.assert_allclose(both["cost_usd_served"], both["cost_usd"], rtol=0, atol=1e-9)
    costs = week.costs[week.costs.controller == "mpc"].set_index("ev")["cost_usd"]
    np.testing.assert_allclose(steps.groupby("ev")["cost_usd"].sum().sort_index(), costs.sort_index(), atol=1e-9)


def _self_signed(tmp: Path) -> tuple[Path, Path]:
    """A key and a self-signed certificate for 127.0.0.1 (cryptography, a dependency of Flower)."""
    import datetime

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "127.0.0.1")])
    now = datetime.datetime.now(datetime.timezone.utc)
    import ipaddress

    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                           critical=False)
            .sign(key, hashes.SHA256()))
    kf, cf = tmp / "csms.key", tmp / "csms.crt"
    kf.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                     serialization.NoEncryption()))
    cf.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return kf, cf


@pytest.mark.slow
def test_over_tls_a_charge_point_connects_with_wss_and_its_password(tiny_run, tmp_path):
    """--certfile / --keyfile: a 2.1 charge point trusting the CSMS's certificate connects over wss:// with its
    password (OCPP security profile 2) and boots; a plain ws:// connection to the same port does not open."""
    import ssl

    key, cert = _self_signed(tmp_path)
    cps = tmp_path / "cps.txt"
    cps.write_text(f"tls-1 {hash_password('pw', iterations=1000)}\n")
    srv = Serve(tmp_path, tiny_run, cps, "--controller", "uncontrolled", "--certfile", str(cert), "--keyfile",
                str(key), "--db", str(tmp_path / "serve.sqlite"))
    context = ssl.create_default_context(cafile=str(cert))

    async def script(cp, call, got, ws):
        return (await cp.call(call.Heartbeat())).current_time

    async def plain() -> str:
        from websockets.asyncio.client import connect

        try:
            async with connect(f"{srv.url}/tls-1", subprotocols=["ocpp2.1"], open_timeout=5):
                return "opened"
        except Exception as exc:  # noqa: BLE001 - which failure it is does not matter, only that it is one
            return type(exc).__name__

    try:
        beat = asyncio.run(_foreign_charge_point(srv.url.replace("ws://", "wss://"), "tls-1", "2.1", script,
                                                 password="pw", ssl_context=context))
        failed = asyncio.run(plain())
        srv.stop()
    finally:
        srv.kill()
    assert beat and failed != "opened"
    assert "serving 1 charge points on wss://127.0.0.1" in srv.text()
