"""``fedcharge charge-point``: simulated EVs that charge at OCPP charge points of a CSMS.

EV i is the i-th charge point of the charge-point file: the run's EV of that line (:func:`ev_profile`: a fleet
EV, or an EV of the line's user type), on the week ``simulate-week`` simulates for it (the same itinerary: the
same Monday, the same seed ``[evaluation.week_seed, i]``). Each EV connects as its charge point (OCPP 2.1 or
2.0.1, HTTP Basic auth with ``password`` where given), boots, and lives its week hour by hour: at a plug-in it
sends StatusNotification (Occupied), TransactionEvent Started with its SoC, and NotifyEVChargingNeeds with the
departure time, the energy it wants and its V2X limits (and, as fedcharge ``customData``, the user's exact SoC_d,
anxious time and d_2, which no OCPP message carries); every hour plugged in a TransactionEvent Updated with its
SoC; at departure TransactionEvent Ended. It applies each hour's SetChargingProfile to its SoC with the battery
model (:meth:`ChargingMDP.next_soc`; 2.1: the signed ``setpoint``, 2.0.1: the ``limit``) and drives as the week
does (:func:`~fedcharge.evaluation.week.driving_soc`).

The EVs keep one clock: hour h starts for all once every EV has had its profile for hour h - 1; ``speed`` N > 0
paces it at 3600 / N wall seconds an hour (``speed`` 0: as fast as the CSMS answers). The trace (one row per EV
and hour: place, SoC before and after, the setpoint applied) is returned and written to ``out`` as CSV.
"""

from __future__ import annotations

import asyncio
import base64
import logging
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import ocpp.messages
import pandas as pd
from ocpp.routing import on
from ocpp.v21 import ChargePoint as ChargePoint21
from ocpp.v21 import call as call21
from ocpp.v201 import ChargePoint as ChargePoint201
from ocpp.v201 import call as call201

from fedcharge.config import Config
from fedcharge.evaluation.week import choose_week_start, driving_soc, driving_soc_per_h
from fedcharge.mdp import ChargingMDP
from fedcharge.serve.charge_points import ChargePointEntry
from fedcharge.serve.control import ev_profile
from fedcharge.serve.ev_session import VENDOR_ID, EVProfile, hour_index
from fedcharge.users import week_itinerary

LOG = logging.getLogger("fedcharge.charge_point")
TRACE_COLUMNS = ["ev", "cp_id", "user_type", "hour", "timestamp", "place", "plugged", "soc", "soc_end", "setpoint_w"]


class _ProfileHandler:
    """The CSMS's SetChargingProfile: the setpoint of the hour it starts, kept for the EV to apply."""

    ev: SimulatedEV

    @on("SetChargingProfile")
    def on_set_charging_profile(self, evse_id: int, charging_profile: dict[str, Any], **_: Any) -> Any:
        sched = charging_profile["charging_schedule"][0]
        period = sched["charging_schedule_period"][0]
        watts = float(period["setpoint"] if "setpoint" in period else period["limit"])
        self.ev.profile(hour_index(self.ev.index, sched["start_schedule"]), watts)
        return self._call_result.SetChargingProfile(status="Accepted")  # type: ignore[attr-defined]


class _Sim201(_ProfileHandler, ChargePoint201):
    pass


class _Sim21(_ProfileHandler, ChargePoint21):
    pass


@dataclass
class SimulatedEV:
    """One EV and its charge point's OCPP connection."""

    position: int
    entry: ChargePointEntry
    ev: EVProfile
    itinerary: Any
    index: pd.DatetimeIndex
    version: str
    wait_s: float
    url: str = ""
    password: str | None = None
    connect_timeout_s: float = 60.0
    soc: float = 0.0
    rows: list[dict[str, Any]] = field(default_factory=list)
    cp: Any = None
    ws: Any = None
    runner: Any = None
    _profiles: dict[int, float] = field(default_factory=dict)
    _events: dict[int, asyncio.Event] = field(default_factory=dict)
    _seq: int = 0
    _tx: str | None = None
    _asked: dict[int, float] = field(default_factory=dict)  # hour -> when its message went
    _received: dict[int, float] = field(default_factory=dict)  # hour -> when its profile came

    def __post_init__(self) -> None:
        self.soc = float(self.itinerary.initial_soc)
        self.mdp = ChargingMDP.from_config(self.ev.cfg)
        self.call = call21 if self.version == "2.1" else call201
        self.plan: dict[int, tuple[Any, int]] = {}  # hour -> (segment, hour within it)
        for seg in self.itinerary.segments:
            for k, h in enumerate(range(seg.start_h, seg.end_h)):
                self.plan[h] = (seg, k)

    def profile(self, hour: int, watts: float) -> None:
        self._profiles[hour] = watts
        self._received.setdefault(hour, time.perf_counter())
        self._events.setdefault(hour, asyncio.Event()).set()

    @property
    def latencies_s(self) -> list[float]:
        """Seconds from each hour's message (the plug-in's charging needs, or the reading) to that hour's profile
        (0 where the profile came first: the CSMS stepped the hour on another EV's reading)."""
        return [max(self._received[h] - t, 0.0) for h, t in self._asked.items() if h in self._received]

    def ts(self, h: int) -> str:
        return self.index[h].isoformat()

    def _meter(self, h: int) -> list[dict[str, Any]]:
        return [{"timestamp": self.ts(h), "sampled_value": [
            {"value": 100.0 * self.soc, "measurand": "SoC", "unit_of_measure": {"unit": "Percent"},
             "custom_data": {"vendor_id": VENDOR_ID, "charge_fraction": self.soc}}]}]

    async def _tx_event(self, h: int, kind: str, trigger: str, **extra: Any) -> None:
        self._seq += 1
        assert self._tx is not None
        await self.send(self.call.TransactionEvent(
            event_type=kind, timestamp=self.ts(h), trigger_reason=trigger, seq_no=self._seq,
            transaction_info={"transaction_id": self._tx, **extra}, evse={"id": 1, "connector_id": 1},
            meter_value=self._meter(h)))

    async def hour(self, h: int) -> None:
        """Live hour ``h``: the messages of a plug-in, a reading or a departure, then the hour's charge or drive."""
        seg, k = self.plan.get(h, (None, 0))
        if seg is None:
            if self._tx is not None and h == self.itinerary.end_h:  # the week's last departure
                await self._depart(h)
            return
        if seg.kind == "plugged":
            if k == 0:
                await self._plug_in(h, seg)
            else:
                self._asked[h] = time.perf_counter()
                await self._tx_event(h, "Updated", "MeterValuePeriodic")
            watts = await self._wait_profile(h)
            before = self.soc
            self.soc = float(self.mdp.next_soc(self.soc, watts / 1000.0 / self.ev.capacity_kwh))
            self._row(h, seg.place, True, before, watts)
        else:
            if k == 0 and self._tx is not None:
                await self._depart(h)
            before = self.soc
            self.soc, _ = driving_soc(self.soc, driving_soc_per_h(seg))
            self._row(h, "driving", False, before, 0.0)

    def _row(self, h: int, place: str, plugged: bool, before: float, watts: float) -> None:
        self.rows.append({"ev": self.position, "cp_id": self.entry.id, "user_type": self.ev.user_type,
                          "hour": h - self.itinerary.start_h, "timestamp": self.ts(h), "place": place,
                          "plugged": plugged, "soc": before, "soc_end": self.soc, "setpoint_w": watts})

    async def _plug_in(self, h: int, seg: Any) -> None:
        s = self.itinerary.sessions[seg.session_index]
        self._tx = uuid.uuid4().hex
        await self.send(self.call.StatusNotification(timestamp=self.ts(h), connector_status="Occupied",
                                                     evse_id=1, connector_id=1))
        await self._tx_event(h, "Started", "CablePluggedIn")
        cap_wh = 1000.0 * self.ev.capacity_kwh
        kw = 1000.0 * self.ev.cfg.battery.a_max * self.ev.capacity_kwh
        want_wh = max(s.soc_departure - self.soc, 0.0) * cap_wh
        needs: dict[str, Any] = {"departure_time": self.ts(seg.end_h)}
        if self.version == "2.1":
            needs |= {"requested_energy_transfer": "AC_BPT", "v2x_charging_parameters": {
                "ev_target_energy_request": want_wh, "max_charge_power": kw,
                "max_discharge_power": -1000.0 * self.ev.cfg.battery.a_min * self.ev.capacity_kwh}}
        else:
            needs |= {"requested_energy_transfer": "AC_three_phase", "ac_charging_parameters": {
                "energy_amount": int(round(want_wh)), "ev_min_current": 6, "ev_max_current": 32, "ev_max_voltage": 400}}
        self._asked[h] = time.perf_counter()
        custom = {"vendor_id": VENDOR_ID, "departure_fraction": s.soc_departure, "anxious_time": self.ts(s.anxious_h),
                  "d2": s.d2}
        await self.send(self.call.NotifyEVChargingNeeds(evse_id=1, charging_needs=needs, custom_data=custom))

    async def _depart(self, h: int) -> None:
        await self._tx_event(h, "Ended", "EVCommunicationLost", stopped_reason="EVDisconnected")
        await self.send(self.call.StatusNotification(timestamp=self.ts(h), connector_status="Available",
                                                     evse_id=1, connector_id=1))
        self._tx = None

    async def _wait_profile(self, h: int) -> float:
        """The setpoint of hour ``h`` once the CSMS sends it (reconnecting if the connection drops meanwhile); 0 W
        after ``wait_s`` without one."""
        ev = self._events.setdefault(h, asyncio.Event())
        deadline = time.monotonic() + self.wait_s
        while not ev.is_set():
            waiter = asyncio.ensure_future(ev.wait())
            done, _ = await asyncio.wait({waiter, self.runner}, timeout=max(deadline - time.monotonic(), 0.0),
                                         return_when=asyncio.FIRST_COMPLETED)
            waiter.cancel()
            if ev.is_set():
                break
            if self.runner in done:  # the connection dropped: back, and the CSMS sends the hour's profile again
                await self.connect()
                continue
            LOG.warning("%s: hour %s: no profile from the CSMS within %g s: 0 W", self.entry.id, self.ts(h),
                        self.wait_s)
            return 0.0
        return self._profiles[h]

    async def connect(self) -> None:
        """Open the charge point's connection (:func:`open_connection`, for ``connect_timeout_s``) and boot."""
        headers = {}
        if self.password is not None:
            token = base64.b64encode(f"{self.entry.id}:{self.password}".encode()).decode()
            headers["Authorization"] = "Basic " + token
        self.ws = await open_connection(f"{self.url.rstrip('/')}/{self.entry.id}", f"ocpp{self.version}", headers,
                                        self.connect_timeout_s)
        self.cp = (_Sim21 if self.version == "2.1" else _Sim201)(self.entry.id, self.ws, response_timeout=60)
        self.cp.ev = self
        self.runner = asyncio.ensure_future(self.cp.start())
        station = {"model": "fedcharge-sim", "vendor_name": "fedcharge"}
        await self.send(self.call.BootNotification(charging_station=station, reason="PowerUp"))

    async def send(self, payload: Any) -> Any:
        """``payload`` to the CSMS and its answer; a connection that drops meanwhile is opened again and the
        payload sent once more."""
        while True:
            task = asyncio.ensure_future(self.cp.call(payload, suppress=False))
            done, _ = await asyncio.wait({task, self.runner}, return_when=asyncio.FIRST_COMPLETED)
            if task in done and (task.exception() is None or not self.runner.done()):
                return task.result()
            task.cancel()
            LOG.info("%s: the connection dropped: reconnecting", self.entry.id)
            await self.connect()

    async def close(self) -> None:
        if self.runner is not None:
            self.runner.cancel()
        if self.ws is not None:
            await self.ws.close()


async def open_connection(url: str, subprotocol: str, headers: dict[str, str], timeout_s: float) -> Any:
    """A WebSocket connection to ``url``, retried every 0.5 s for ``timeout_s`` seconds as a charger does while
    the CSMS is starting or going down: refused, or closed before its handshake's answer. A handshake the CSMS
    answers with a refusal (a wrong password: HTTP 401) is raised at once."""
    from websockets.asyncio.client import connect  # as the CSMS's server: only where EVs connect
    from websockets.exceptions import InvalidMessage  # likewise

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return await connect(url, subprotocols=[subprotocol],  # type: ignore[list-item]
                                 additional_headers=headers, ping_interval=None)
        except (OSError, InvalidMessage):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.5)


def build_evs(cfg: Config, prices: Any, entries: list[ChargePointEntry], version: str,
              wait_s: float = 30.0) -> list[SimulatedEV]:
    """The simulated EVs of ``entries`` (EV i: the i-th), each on ``simulate-week``'s itinerary for it."""
    n = cfg.prices.history_h
    start, _ = choose_week_start(prices, n)
    evs = []
    for i, entry in enumerate(entries):
        ev = ev_profile(cfg, entry, i)
        itin = week_itinerary(ev.cfg.users.type_named(ev.user_type), ev.cfg.users, ev.cfg.battery, start, prices,
                              np.random.default_rng([cfg.evaluation.week_seed, i]), history_h=n)
        evs.append(SimulatedEV(i, entry, ev, itin, prices.series.index, version, wait_s))
    return evs


async def run_charge_points(evs: list[SimulatedEV], url: str, password: str | None = None,
                            speed: float = 0.0, connect_timeout_s: float = 60.0,
                            hours: int | None = None) -> pd.DataFrame:
    """Connect every EV to the CSMS at ``url`` (a refused or dropped connection retried for ``connect_timeout_s``),
    live the week (``hours``: its first hours only), close; the trace (:data:`TRACE_COLUMNS`)."""
    ocpp.messages.ASYNC_VALIDATION = False  # as in the CSMS: each message's schema check in the event loop
    try:
        for e in evs:
            e.url, e.password, e.connect_timeout_s = url, password, connect_timeout_s
            await e.connect()
        first = min(e.itinerary.start_h for e in evs)
        last = max(e.itinerary.end_h for e in evs)
        if hours is not None:
            last = min(last, first + hours - 1)
        t0 = time.monotonic()
        for h in range(first, last + 1):
            await asyncio.gather(*(e.hour(h) for e in evs))
            if speed > 0:
                await asyncio.sleep(max(t0 + (h - first + 1) * 3600.0 / speed - time.monotonic(), 0.0))
    finally:
        for e in evs:
            await e.close()
    rows = [r for e in evs for r in e.rows]
    return pd.DataFrame(rows, columns=TRACE_COLUMNS)


def latency_summary(evs: list[SimulatedEV]) -> str | None:
    """p50 / p99 of the EVs' :attr:`SimulatedEV.latencies_s` (None: none measured)."""
    lat = np.array([x for e in evs for x in e.latencies_s]) * 1000.0
    if not lat.size:
        return None
    return (f"a message to its hour's profile: p50 {np.percentile(lat, 50):.1f} ms, p99 {np.percentile(lat, 99):.1f} "
            f"ms ({lat.size} hours)")


def write_trace(trace: pd.DataFrame, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    path = out / "charge_point_trace.csv"
    trace.to_csv(path, index=False, float_format="%.17g")
    return path
