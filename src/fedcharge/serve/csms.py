"""The CSMS of ``fedcharge serve``: OCPP 2.0.1 and 2.1 charge points over WebSockets, each plugged-in EV
controlled every hour by the run's policy (or a reference controller), under a site limit.

A charge point connects to ``ws://HOST:PORT/<id>`` offering the subprotocol ``ocpp2.1`` or ``ocpp2.0.1``
(2.1 preferred); an id that is not in the charge-point file, a wrong password (HTTP Basic auth, OCPP security
profiles 1 and 2) or no OCPP subprotocol is refused at the handshake. The messages handled (the ``ocpp``
package's routing and schema validation on both versions): BootNotification, Heartbeat, StatusNotification,
Authorize, TransactionEvent (Started / Updated / Ended) and MeterValues (the SoC, energy and power), and
NotifyEVChargingNeeds (the departure, the energy or SoC wanted). Any other action is answered with OCPP's
NotImplemented; a frame that is not OCPP with FormatViolation; a value the session cannot use (a SoC of 140 %,
a departure before the plug-in, an unknown transaction) with PropertyConstraintViolation, and a log line. The
connection stays up.

Control (:meth:`CSMS.control_due`): the CSMS's hour is the newest hour a charger's timestamp names (the chargers'
clock; ``fedcharge charge-point --speed`` paces it) or, with ``speed`` > 0, its own clock, which also moves the
hour for chargers that send no reading. A session is stepped for its hour on its charger's reading of that hour
(the SoC read is the state), or :data:`GRACE_S` after the hour began where none comes; all the sessions whose
readings came meanwhile are stepped at once (one policy call). Under a site limit an hour's step waits for every
session's reading (or the grace), so that the limit is shared by urgency. A step is the controller's action,
projected onto the battery's limits, scaled to the site limit (:mod:`fedcharge.serve.site`), played through the
environment, and sent as SetChargingProfile (TxProfile, absolute, the hour): OCPP 2.0.1 a charging limit in W
(a discharge is not expressible: 0, logged), OCPP 2.1 a ``CentralSetpoint`` period with the signed setpoint in
W, so a V2G discharge reaches the charger. A rejected profile is flagged on its session. Every connection,
transaction, reading, step and flag goes to the SQLite database (:mod:`fedcharge.serve.store`).
"""

from __future__ import annotations

import asyncio
import base64
import datetime
import http
import json
import logging
import time
from html import escape
from typing import Any, cast
from urllib.parse import unquote

import numpy as np
import ocpp.messages
import pandas as pd
from ocpp.exceptions import OCPPError, PropertyConstraintViolationError
from ocpp.messages import CallError
from ocpp.routing import after, on
from ocpp.v21 import ChargePoint as ChargePoint21
from ocpp.v21 import call as call21
from ocpp.v201 import ChargePoint as ChargePoint201
from ocpp.v201 import call as call201

from fedcharge.serve import GRACE_S
from fedcharge.serve.charge_points import ChargePointEntry
from fedcharge.serve.control import ServeSetup
from fedcharge.serve.ev_session import (
    SOC_RESOLUTION,
    VENDOR_ID,
    EVProfile,
    ServedSession,
    SessionInputError,
    soc_fraction,
)
from fedcharge.serve.price_feed import PriceFeed
from fedcharge.serve.site import allocate_kw
from fedcharge.serve.store import ServeStore

#: seconds the first message of a control step's batch waits at most for the messages that come with it
BATCH_S = 0.005

#: seconds a control step spends at most on starting sessions (a plug-in's environment and forecast: ~3 ms each);
#: the sessions left start in the next step, so that a burst of plug-ins does not hold up the hour's readings
START_BUDGET_S = 0.01

#: the OCPP subprotocols served, the preferred first
PROTOCOLS = ("ocpp2.1", "ocpp2.0.1")
LOG = logging.getLogger("fedcharge.serve")


def now_iso() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat().replace("+00:00", "Z")


def _soc_of(meter_values: list[dict[str, Any]] | None) -> tuple[float | None, float | None, float | None, str | None]:
    """(SoC fraction, energy Wh, power W, timestamp) of the newest sampled values of OCPP meter values."""
    soc = energy = power = None
    at = None
    for mv in meter_values or []:
        at = mv.get("timestamp", at)
        for sv in mv.get("sampled_value", []):
            what = sv.get("measurand", "Energy.Active.Import.Register")
            if what == "SoC":
                soc = soc_fraction(sv["value"])
                exact = sv.get("custom_data") or {}  # fedcharge's simulator: the fraction its percent rounds
                if exact.get("vendor_id") == VENDOR_ID and "charge_fraction" in exact:
                    soc_fraction(100.0 * float(exact["charge_fraction"]))  # the same range check
                    soc = float(exact["charge_fraction"])
            elif what == "Energy.Active.Import.Register":
                energy = float(sv["value"])
            elif what == "Power.Active.Import":  # W; a discharge is Power.Active.Export
                power = (power or 0.0) + float(sv["value"])
            elif what == "Power.Active.Export":
                power = (power or 0.0) - float(sv["value"])
    return soc, energy, power, at


#: a charger's metered power is off its profile where it differs from the setpoint sent by more than this share of
#: the charger's power
POWER_TOLERANCE = 0.1


class CSMS:
    """The served EVs' sessions and their control (see the module docstring)."""

    def __init__(self, setup: ServeSetup, entries: dict[str, ChargePointEntry], store: ServeStore, *,
                 site_limit_kw: float | None = None, heartbeat_s: int = 300, grace_s: float = GRACE_S,
                 speed: float = 0.0, feed: PriceFeed | None = None) -> None:
        self.setup, self.entries, self.store = setup, entries, store
        self.site_limit_kw, self.heartbeat_s, self.grace_s, self.speed = site_limit_kw, heartbeat_s, grace_s, speed
        self.feed = feed if feed is not None else PriceFeed(setup.prices)
        self.profiles: dict[str, EVProfile] = {e.id: setup.profile(e, i) for i, e in enumerate(entries.values())}
        self.sessions: dict[str, ServedSession] = {}
        self.open: dict[str, ServedSession] = {}  # the sessions not ended (what a control step looks at)
        self.evse: dict[tuple[str, int], str] = {}  # (charge point, EVSE) -> its open transaction
        self.points: dict[str, Any] = {}  # charge point id -> its connection (an ocpp ChargePoint)
        self.clock_hour = -1
        self._profile_ids: dict[str, int] = {}
        self._scheduled_at: float | None = None  # when the control step to come was asked for (None: none is)
        self._tasks: set[asyncio.Task[Any]] = set()
        self._hours: dict[str, int] = {}
        self._unpriced: set[int] = set()  # hours stepped before the prices said them (logged once)
        self._began: dict[int, float] = {}  # hour -> when (time.monotonic) the CSMS's clock reached it
        self._origin: tuple[pd.Timestamp, float] | None = None  # the CSMS's own clock: (a time, when it was read)
        self.latencies_ms: list[float] = []  # a reading to its hour's profile, each step that had one
        self.plug_in_latencies_ms: list[float] = []  # a plug-in's last message to its first profile
        if self.profiles:
            setup.warm_up(next(iter(self.profiles.values())), len(self.profiles))
        self.resumed = self.resume()

    def resume(self) -> int:
        """Rebuild the transactions the database holds open (a CSMS restarted mid-week): each with what its
        charger said, its environment replayed through the hours already stepped (the SoC each started from and
        the action applied), so that it continues where it was when its charger reconnects. Returns how many."""
        n = 0
        for t in self.store.open_transactions():
            cp, tx = t["cp_id"], t["transaction_id"]
            if cp not in self.profiles:
                LOG.warning("transaction %s of charge point %s is open, but %s is no longer in the charge-point "
                            "file: not resumed", tx, cp, cp)
                continue
            s = ServedSession(tx, cp, self.profiles[cp], arrival_h=int(t["arrival_h"]), evse_id=int(t["evse_id"]))
            if t["soc_arrival"] is not None:
                s.soc, s.soc_hour = float(t["soc_arrival"]), s.arrival_h
            if t["departure_h"] is not None:  # its control had started
                s.departure_h, s.soc_departure = int(t["departure_h"]), float(t["soc_departure"])
                s.anxious_h, s.d2 = int(t["anxious_h"]), float(t["d2"])
                s.defaults_used = json.loads(t["defaults_used"] or "[]")
                env, controller = self.setup.env_and_controller(s.ev)
                s.start(env, controller, self.feed, shadow=self.setup.uncontrolled(s.ev))
                self._profile_ids.setdefault(tx, len(self._profile_ids) + 1)
                for row in t["steps"]:
                    if abs(float(row["soc"]) - s.state_soc) > SOC_RESOLUTION:  # the measured SoC it started from
                        s.obs = env.set_soc(float(row["soc"]))
                    s.step(float(row["action"]))
            self.sessions[tx] = self.open[tx] = s
            self.evse[(cp, int(t["evse_id"]))] = tx
            n += 1
        self.clock_hour = self.store.latest_hour()
        self._began[self.clock_hour] = time.monotonic()  # the hour's readings may come again, with the chargers
        if n:
            LOG.info("resumed %d open transactions from %s (up to hour %s)", n, self.store.path,
                     self.feed.time(self.clock_hour) if self.clock_hour >= 0 else "-")
        return n

    async def reconnected(self, cp_id: str) -> None:
        """A charge point that booted (again): the profile of the current hour of each of its sessions, once more
        (it may have been lost with the connection, or with a CSMS that restarted)."""
        for s in list(self.open.values()):
            if s.cp_id == cp_id and s.k > 0 and s.hour - 1 == self.clock_hour:
                await self._send_profile(s, s.hour - 1, self._sent_w(s), 1000.0 * s.setpoint_kw)

    # ------------------------------------------------------------------ the WebSocket side
    def check_request(self, connection: Any, request: Any) -> Any:
        """websockets' ``process_request``: the operator's status page (``/`` and ``/status.json``, plain HTTP GET);
        else refuse an unknown id, a wrong password or no OCPP subprotocol."""
        path = request.path.split("?", 1)[0]
        if path in ("/", "/status.json") and "upgrade" not in request.headers.get("Connection", "").lower():
            body, kind = ((json.dumps(self.status(), indent=1), "application/json") if path == "/status.json"
                          else (status_html(self.status()), "text/html; charset=utf-8"))
            resp = connection.respond(http.HTTPStatus.OK, body)
            del resp.headers["Content-Type"]
            resp.headers["Content-Type"] = kind
            return resp
        cp_id = unquote(path.rstrip("/").rsplit("/", 1)[-1])
        entry = self.entries.get(cp_id)
        if entry is None:
            LOG.warning("refused %s: charge point %r is not in the charge-point file", request.path, cp_id)
            return connection.respond(http.HTTPStatus.NOT_FOUND, f"unknown charge point {cp_id!r}\n")
        if entry.password_hash is not None:
            user, password = _basic_auth(request.headers.get("Authorization"))
            if user != cp_id or not entry.check_password(password):
                LOG.warning("refused %s: %s", cp_id, "no HTTP Basic auth" if user is None else "wrong id or password")
                resp = connection.respond(http.HTTPStatus.UNAUTHORIZED, "wrong charge point id or password\n")
                resp.headers["WWW-Authenticate"] = 'Basic realm="fedcharge"'
                return resp
        offered = [p.strip() for h in request.headers.get_all("Sec-WebSocket-Protocol") for p in h.split(",")]
        if not any(p in offered for p in PROTOCOLS):
            LOG.warning("refused %s: offers no OCPP subprotocol of %s (offered: %s)", cp_id, PROTOCOLS, offered)
            return connection.respond(http.HTTPStatus.BAD_REQUEST,
                                      f"offer the subprotocol {' or '.join(PROTOCOLS)}\n")
        return None

    def status(self) -> dict[str, Any]:
        """What the operator's page shows: the hour, the site's power against its limit, today's cost against
        uncontrolled charging (every session's steps of the hour's local day), each charge point and its session."""
        h = self.clock_hour
        live = [s for s in self.sessions.values() if s.env is not None and not s.ended]
        day: dict[str, Any] = {}
        if h >= 0:
            first = h
            while first > 0 and self.feed.time(first - 1).date() == self.feed.time(h).date():
                first -= 1
            got = self.store.rows("SELECT COALESCE(SUM(cost_usd), 0) AS c, COALESCE(SUM(uncontrolled_cost_usd), 0) "
                                  "AS u FROM steps WHERE hour BETWEEN ? AND ?", (first, h))[0]
            day = {"date": str(self.feed.time(h).date()), "cost_usd": got["c"], "uncontrolled_cost_usd": got["u"]}
        by_cp = {s.cp_id: s for s in live}
        points = []
        for cp_id in self.entries:
            s = by_cp.get(cp_id)
            conn = self.points.get(cp_id)
            row: dict[str, Any] = {"id": cp_id, "connected": conn is not None,
                                   "ocpp": None if conn is None else conn._ocpp_version, "session": None}
            if s is not None and s.session is not None:
                row["session"] = {
                    "transaction_id": s.transaction_id, "soc": s.soc,
                    "soc_read_at": None if s.soc_hour is None else self.feed.time(s.soc_hour).isoformat(),
                    "soc_next_hour": s.state_soc,
                    "soc_departure": s.session.soc_departure,
                    "departure": self.feed.time(s.session.departure_h).isoformat(),
                    "setpoint_kw": s.setpoint_kw, "cost_usd": s.cost_usd,
                    "uncontrolled_cost_usd": s.uncontrolled_cost_usd, "flags": list(s.flags)}
            points.append(row)
        return {"hour": None if h < 0 else self.feed.time(h).isoformat(), "controller": self.setup.controller,
                "site": {"power_kw": sum(s.setpoint_kw for s in live if s.hour == h + 1),
                         "limit_kw": self.site_limit_kw},
                "today": day, "charge_points": points}

    @staticmethod
    def select_subprotocol(connection: Any, offered: Any) -> str | None:
        return next((p for p in PROTOCOLS if p in offered), None)

    async def handle(self, ws: Any) -> None:
        """One charge point's connection, until it closes."""
        cp_id = unquote(ws.request.path.split("?", 1)[0].rstrip("/").rsplit("/", 1)[-1])
        version = ws.subprotocol
        cls = Served21 if version == "ocpp2.1" else Served201
        cp = cls(cp_id, ws, self)
        old = self.points.get(cp_id)
        if old is not None:
            LOG.warning("%s connected again: the older connection is closed", cp_id)
            await old._connection.close()
        self.points[cp_id] = cp
        self.store.connected(cp_id, version, now_iso())
        LOG.info("%s connected (%s)", cp_id, version)
        try:
            await cp.start()
        except Exception as exc:  # the connection closed (or broke): the sessions stay for a reconnect
            LOG.info("%s disconnected (%s)", cp_id, type(exc).__name__)
        finally:
            if self.points.get(cp_id) is cp:
                del self.points[cp_id]
            self.store.disconnected(cp_id, now_iso())

    # ------------------------------------------------------------------ the chargers' messages
    def hour_of(self, timestamp: str) -> int:
        """The hour (:meth:`PriceFeed.hour`) of a charger's timestamp, remembered (every charger names the same
        hours)."""
        h = self._hours.get(timestamp)
        if h is None:
            h = self._hours[timestamp] = self.feed.hour(timestamp)
            if len(self._hours) > 100_000:
                self._hours.clear()
        return h

    def tick(self, timestamp: str | None) -> None:
        """A charger's timestamp: the CSMS's hour moves to the newest hour named (the first one named also sets
        the CSMS's own clock going, with ``speed`` > 0)."""
        if timestamp is None:
            return
        h = self.hour_of(timestamp)
        if self._origin is None and self.speed > 0:
            self._origin = (pd.Timestamp(timestamp), time.monotonic())
        self.advance(h)

    def advance(self, h: int) -> None:
        """The CSMS's hour moves to ``h`` (if later); the sessions that send no reading of it are stepped
        :attr:`grace_s` later."""
        if h <= self.clock_hour:
            return
        self.clock_hour = h
        self._began[h] = time.monotonic()
        for old in [k for k in self._began if k < h - 1]:
            del self._began[old]
        self._kick_later()

    def _kick_later(self) -> None:
        """:meth:`kick` once :attr:`grace_s` has passed."""
        try:
            asyncio.get_running_loop().call_later(self.grace_s, self.kick)
        except RuntimeError:  # no event loop (a CSMS driven by hand, as in tests): control_due is called by them
            pass

    def _expired(self, h: int, now: float) -> bool:
        """Whether hour ``h``'s grace is over: a later hour began, or ``h`` began :attr:`grace_s` ago."""
        return h < self.clock_hour or now - self._began.get(h, now) >= self.grace_s

    async def own_clock(self) -> None:
        """With ``speed`` > 0: the CSMS's clock, ``speed`` times real time from the first timestamp a charger
        sends, moves the hour for chargers that send no reading each hour."""
        while True:
            if self._origin is None:
                await asyncio.sleep(0.05)
                continue
            t, at = self._origin
            now = t + pd.Timedelta(seconds=self.speed * (time.monotonic() - at))
            nxt = now.floor("h") + pd.Timedelta(hours=1)
            await asyncio.sleep((nxt - now).total_seconds() / self.speed + 1e-3)
            self.advance(self.feed.hour(nxt + pd.Timedelta(seconds=1)))
            self.kick()

    async def watch_prices(self, every_s: float = 2.0) -> None:
        """With ``--prices FILE``: the file re-read whenever it changes, every open session repriced."""
        while True:
            await asyncio.sleep(every_s)
            if self.feed.refresh():
                for s in self.open.values():
                    if s.env is not None:
                        s.reprice(self.feed)

    def transaction_event(self, cp_id: str, event_type: str, timestamp: str, transaction_id: str, evse_id: int,
                          meter_value: list[dict[str, Any]] | None) -> None:
        soc, energy, power, _ = _soc_of(meter_value)
        h = self.hour_of(timestamp)
        if event_type == "Started":
            if transaction_id in self.sessions:
                raise SessionInputError(f"transaction {transaction_id} has started already")
            s = ServedSession(transaction_id, cp_id, self.profiles[cp_id], arrival_h=h, evse_id=evse_id)
            s.heard(h)
            if soc is not None:
                s.measure(soc, h)
            self.sessions[transaction_id] = self.open[transaction_id] = s
            self.evse[(cp_id, evse_id)] = transaction_id
            self.store.started(transaction_id, cp_id, evse_id, timestamp, h, soc)
            LOG.info("%s: transaction %s started at %s, SoC %s", cp_id, transaction_id, timestamp,
                     "not sent" if soc is None else f"{100 * soc:.1f} %")
            self.tick(timestamp)
            if not s.ready:  # the charger may say the rest (NotifyEVChargingNeeds); else defaults after the grace
                self._kick_later()
            return
        open_s = self.sessions.get(transaction_id)
        if open_s is None or open_s.cp_id != cp_id or open_s.ended:
            raise SessionInputError(f"transaction {transaction_id} is not open at charge point {cp_id}")
        s = open_s
        self.store.reading(cp_id, transaction_id, timestamp, h, soc, energy, power)
        s.heard(h)
        if soc is not None:
            s.measure(soc, h)
        if power is not None:
            self._check_power(s, h, power)
        if event_type == "Ended":
            s.ended = True
            self.open.pop(transaction_id, None)
            self.evse.pop((cp_id, evse_id), None)
            self.store.ended(transaction_id, timestamp, soc)
            LOG.info("%s: transaction %s ended at %s", cp_id, transaction_id, timestamp)
        self.tick(timestamp)

    def meter_values(self, cp_id: str, evse_id: int, meter_value: list[dict[str, Any]]) -> None:
        soc, energy, power, at = _soc_of(meter_value)
        if at is None:
            raise SessionInputError("meter values without a timestamp")
        h = self.hour_of(at)
        tx = self.evse.get((cp_id, evse_id))
        self.store.reading(cp_id, tx, at, h, soc, energy, power)
        if tx is not None:
            self.sessions[tx].heard(h)
        if tx is not None and soc is not None:
            self.sessions[tx].measure(soc, h)
        if tx is not None and power is not None:
            self._check_power(self.sessions[tx], h, power)
        self.tick(at)

    def charging_needs(self, cp_id: str, evse_id: int, needs: dict[str, Any], custom: dict[str, Any] | None) -> None:
        tx = self.evse.get((cp_id, evse_id))
        if tx is None:
            raise SessionInputError(f"no transaction is open at charge point {cp_id} EVSE {evse_id}")
        s = self.sessions[tx]
        s.heard(s.arrival_h, latest=s.k == 0)
        dep = needs.get("departure_time")
        ours = custom if custom and custom.get("vendor_id") == VENDOR_ID else {}
        soc_d = ours.get("departure_fraction")
        if soc_d is None:  # the charger's own terms: a target SoC (2.1) or the energy wanted
            v2x = needs.get("v2x_charging_parameters") or {}
            if v2x.get("target_soc") is not None:
                soc_d = float(v2x["target_soc"]) / 100.0
            else:
                said = (v2x.get("ev_target_energy_request"),
                        (needs.get("ac_charging_parameters") or {}).get("energy_amount"),
                        (needs.get("dc_charging_parameters") or {}).get("energy_amount"))
                wh = next((w for w in said if w is not None), None)
                if wh is not None and s.soc is not None:
                    soc_d = min(max(s.soc + float(wh) / 1000.0 / s.ev.capacity_kwh, 0.0), 1.0)
        anx = ours.get("anxious_time")
        s.needs(departure_h=None if dep is None else self.hour_of(dep),
                soc_departure=None if soc_d is None else float(soc_d),
                anxious_h=None if anx is None else self.hour_of(anx),
                d2=None if ours.get("d2") is None else float(ours["d2"]))
        LOG.info("%s: transaction %s: departure %s, SoC wanted %s", cp_id, tx, dep,
                 "not sent" if soc_d is None else f"{100 * float(soc_d):.1f} %")

    # ------------------------------------------------------------------ control
    def kick(self) -> None:
        """A message came: :meth:`control_due` runs once the messages that came with it are handled (one control
        step for all of them), or now where the first of them has waited :data:`BATCH_S`."""
        now = time.monotonic()
        if self._scheduled_at is None:
            self._scheduled_at = now
            try:
                asyncio.get_running_loop().call_soon(self._scheduled_step)
            except RuntimeError:  # no event loop (a CSMS driven by hand): control_due is called by its driver
                self._scheduled_at = None
        elif now - self._scheduled_at >= BATCH_S:
            self.control_due()

    def _scheduled_step(self) -> None:
        if self._scheduled_at is not None:
            self.control_due()

    def _spawn(self, work: Any, what: str, eager: bool = False) -> None:
        """Run the coroutine ``work`` as a task of its own, kept until it ends; an error in it is logged with its
        traceback, naming ``what`` (the CSMS goes on serving). ``eager``: run it now up to where it first waits
        (a profile's frame leaves at once, not after the other chargers' messages already waiting)."""
        task = asyncio.ensure_future(_started(work) if eager else work)
        self._tasks.add(task)

        def done(t: asyncio.Task[Any]) -> None:
            self._tasks.discard(t)
            if not t.cancelled() and t.exception() is not None:
                LOG.error("%s failed: %s", what, t.exception(), exc_info=t.exception())

        task.add_done_callback(done)

    def _sent_w(self, s: ServedSession) -> float:
        """The setpoint (W) a session's charger is sent: signed in OCPP 2.1; in 2.0.1 (or offline) a limit, never
        a discharge."""
        cp = self.points.get(s.cp_id)
        w = 1000.0 * s.setpoint_kw
        return w if cp is not None and cp._ocpp_version == "2.1" else max(w, 0.0)

    def control_due(self) -> None:
        """One control step: each session whose charger's message of its hour has come (or whose hour's grace is
        over) is stepped, all of an hour at once. Under a site limit an hour waits until every session's message
        has come (or the grace is over), so that the limit is shared among all of them by urgency."""
        self._scheduled_at = None
        now = time.monotonic()
        for s in list(self.open.values()):
            if s.env is None and not s.ended and (s.ready or now - s.opened_at >= self.grace_s):
                if time.monotonic() - now > START_BUDGET_S:  # the rest in the next step: readings go first
                    self.kick()
                    break
                self._start(s)  # what the charger did not say, from the defaults
        live = [s for s in self.open.values() if s.env is not None and not s.ended and not s.done]
        due = [s for s in live if s.hour <= self.clock_hour and (s.heard_h >= s.hour or self._expired(s.hour, now))]
        if self.site_limit_kw is not None:
            stepping = {id(s) for s in due}
            waiting = {s.hour for s in live if s.hour <= self.clock_hour and id(s) not in stepping}
            due = [s for s in due if s.hour not in waiting]
        if not due:
            return
        sends = []
        with self.store.batch():  # one commit for the step, before any profile leaves
            for h in sorted({s.hour for s in due}):
                now_h = [s for s in due if s.hour == h]
                held = sum(s.setpoint_kw for s in live if s.hour == h + 1)  # the sessions stepped this hour
                sends += self._step_hour(h, now_h, held)
        for send in sends:  # each charger answers in its own time: a slow or vanished one holds up no other
            self._spawn(send, "sending a profile", eager=True)

    def _start(self, s: ServedSession) -> None:
        if not s.can_start:  # it waits for its charger to say it (flagged once)
            why = ("not controlled yet: " + ("no departure: neither NotifyEVChargingNeeds nor a departure= default"
                                             if s.departure_h is None and "departure" not in s.ev.defaults else
                                             "no SoC: neither a SoC reading nor a soc= default"))
            if why not in s.flags:
                s.flag(why)
                self._flag(s, why)
            return
        s.fill_defaults(self.feed)
        env, controller = self.setup.env_and_controller(s.ev)
        try:
            s.start(env, controller, self.feed, shadow=self.setup.uncontrolled(s.ev))
        except SessionInputError as exc:
            s.ended = True
            self.open.pop(s.transaction_id, None)
            self._flag(s, f"not controlled: {exc}")
            return
        assert s.session is not None
        self.store.planned(s.transaction_id, s.session.soc_arrival, s.session.departure_h, s.session.soc_departure,
                           s.session.anxious_h, s.session.d2, s.defaults_used)
        self._profile_ids.setdefault(s.transaction_id, len(self._profile_ids) + 1)
        if s.defaults_used:
            LOG.info("%s: transaction %s uses defaults: %s", s.cp_id, s.transaction_id, "; ".join(s.defaults_used))

    def _requests(self, sessions: list[ServedSession]) -> list[float]:
        """The controllers' actions for the sessions' current states: with one policy for all, one call for the
        hour (each row what the EV's own call gives, bit for bit), else each session's controller."""
        if self.setup.one_policy and len(sessions) > 1:
            agents = [s.controller.policy_for(s.ev.user_type) for s in sessions]
            obs = np.stack([cast(np.ndarray, s.obs) for s in sessions])
            return [float(np.float64(a)) for a in agents[0].act_rows(obs, agents)]
        return [s.request() for s in sessions]

    def _step_hour(self, h: int, sessions: list[ServedSession], held_kw: float) -> list[Any]:
        """Step ``sessions`` (all at hour ``h``), the site's ``held_kw`` already given this hour; their profiles'
        sends, to be run."""
        if h >= self.feed.known_h and h not in self._unpriced:
            self._unpriced.add(h)
            LOG.warning("hour %s has no price yet (the prices end at %s): priced at the last known price",
                        self.feed.time(h), self.feed.index[-1])
        asked = self._requests(sessions)
        projected = [float(s.env.mdp.project(a, s.state_soc)) for s, a in zip(sessions, asked)]  # type: ignore[union-attr]
        kw = allocate_kw([a * s.ev.capacity_kwh for s, a in zip(sessions, projected)],
                         [s.slack_h(s.env.mdp) for s in sessions], self.site_limit_kw, held_kw)  # type: ignore[union-attr]
        sends = []
        for s, a_asked, p in zip(sessions, asked, kw):
            soc = s.state_soc
            info = s.step(p / s.ev.capacity_kwh)
            setpoint_w, sent_w = 1000.0 * s.setpoint_kw, self._sent_w(s)
            self.store.step(s.cp_id, s.transaction_id, {
                "hour": h, "k": s.k - 1, "timestamp": self.feed.time(h).isoformat(), "soc": soc, "soc_end": info["soc"],
                "action_requested": a_asked, "action": info["action_applied"], "setpoint_w": setpoint_w,
                "sent_w": sent_w, "price_usd_per_mwh": info["price_usd_per_mwh"], "energy_kwh": info["energy_kwh"],
                "cost_usd": info["cost_usd"], "reward": info["reward"], "profile_status": None,
                "uncontrolled_cost_usd": info.get("uncontrolled_cost_usd")})
            sends.append(self._send_profile(s, h, sent_w, setpoint_w, stepped=True))
        return sends

    async def _send_profile(self, s: ServedSession, h: int, sent_w: float, setpoint_w: float,
                            stepped: bool = False) -> None:
        """SetChargingProfile of hour ``h`` to the session's charger (``stepped``: just stepped, not sent again);
        its answer recorded, a refusal flagged."""
        cp = self.points.get(s.cp_id)
        k = s.k - 1
        if cp is None:
            self._flag(s, f"hour {h}: charge point offline, no profile sent")
            self.store.profile_status(s.transaction_id, k, "offline")
            return
        if setpoint_w < 0 and cp._ocpp_version != "2.1":
            LOG.info("%s: hour %d: the controller discharges %.0f W; OCPP 2.0.1 cannot express a discharge: "
                     "limit 0 W", s.cp_id, h, -setpoint_w)
        payload = set_charging_profile(cp._ocpp_version, s.evse_id, self._profile_ids[s.transaction_id],
                                       s.transaction_id, self.feed.time(h).isoformat(), sent_w)
        if stepped and s.heard_h == h:  # the step followed a reading of its hour
            (self.plug_in_latencies_ms if k == 0 else self.latencies_ms).append(
                1000.0 * (time.perf_counter() - s.heard_at))
        try:  # the profile is built here and checked against OCPP's schema in the tests: not validated each time
            res = await cp.call(payload, suppress=False, skip_schema_validation=True)
            status = str(res.status)
        except (OCPPError, asyncio.TimeoutError, ConnectionError, Exception) as exc:  # noqa: BLE001 - a charger's fault
            status = f"error: {type(exc).__name__}: {exc}"
        self.store.profile_status(s.transaction_id, k, status)
        if status != "Accepted":
            self._flag(s, f"hour {h}: SetChargingProfile {status}")

    def _check_power(self, s: ServedSession, hour: int, power_w: float) -> None:
        """A metered power (W, > 0 charging) read during an hour already stepped: flagged where it is off the
        setpoint sent for that hour by more than :data:`POWER_TOLERANCE` of the charger's power."""
        if s.env is None or s.k == 0 or hour != s.hour - 1:
            return
        sent = self._sent_w(s)
        charger_w = 1000.0 * s.ev.cfg.battery.a_max * s.ev.capacity_kwh
        if abs(power_w - sent) > POWER_TOLERANCE * charger_w:
            s.flag(f"hour {hour}: metered {power_w:.0f} W does not follow the setpoint of {sent:.0f} W")
            self._flag(s, s.flags[-1])

    def _flag(self, s: ServedSession, why: str) -> None:
        LOG.warning("%s: transaction %s: %s", s.cp_id, s.transaction_id, why)
        self.store.flag(s.cp_id, s.transaction_id, now_iso(), why)


def _started(coro: Any) -> Any:
    """``coro`` run now up to where it first waits, and on from there as a task's coroutine (what Python 3.12's
    eager tasks do): a coroutine that sends a frame before it waits sends it now."""
    try:
        first = coro.send(None)
    except StopIteration as done:
        value = done.value

        async def result() -> Any:
            return value
        return result()

    async def rest() -> Any:
        waiting = first
        while True:
            try:
                if waiting is None:  # a bare yield (asyncio.sleep(0)): one turn of the loop
                    await asyncio.sleep(0)
                else:  # the future it waits on (its result or error is read by coro itself), taken as a task takes it
                    waiting._asyncio_future_blocking = False
                    await waiting
            except asyncio.CancelledError:
                if not (waiting is not None and waiting.cancelled()):
                    try:
                        waiting = coro.throw(asyncio.CancelledError())
                    except StopIteration as end:
                        return end.value
                    continue
            except BaseException:  # noqa: BLE001 - the future's error: coro reads it when resumed
                pass
            try:
                waiting = coro.send(None)
            except StopIteration as end:
                return end.value

    return rest()


def set_charging_profile(version: str, evse_id: int, profile_id: int, transaction_id: str, start: str,
                         watts: float) -> Any:
    """The SetChargingProfile of one hour from ``start`` (ISO 8601): a TxProfile, absolute, in W; OCPP 2.1 a
    ``CentralSetpoint`` period with the signed setpoint ``watts``, 2.0.1 a charging limit of ``watts`` (>= 0)."""
    period: dict[str, Any] = {"start_period": 0}
    if version == "2.1":
        period |= {"operation_mode": "CentralSetpoint", "setpoint": watts}
    else:
        period |= {"limit": watts}
    profile = {"id": profile_id, "stack_level": 0, "charging_profile_purpose": "TxProfile",
               "charging_profile_kind": "Absolute", "transaction_id": transaction_id,
               "charging_schedule": [{"id": profile_id, "charging_rate_unit": "W", "start_schedule": start,
                                      "duration": 3600, "charging_schedule_period": [period]}]}
    return (call21 if version == "2.1" else call201).SetChargingProfile(evse_id=evse_id, charging_profile=profile)


def status_html(st: dict[str, Any]) -> str:
    """The status page: :meth:`CSMS.status` as one HTML table, refreshed every 10 s."""
    site, day = st["site"], st["today"]
    limit = "no limit" if site["limit_kw"] is None else f"limit {site['limit_kw']:g} kW"
    rows = []
    for p in st["charge_points"]:
        s = p["session"] or {}
        cells = [p["id"], p["ocpp"] or "offline"] + ([
            f"{100 * s['soc']:.1f} %", f"{100 * s['soc_departure']:.0f} %", s["departure"], f"{s['setpoint_kw']:.2f}",
            f"{s['cost_usd']:.2f}", f"{s['uncontrolled_cost_usd']:.2f}", "; ".join(s["flags"])] if s else [""] * 7)
        rows.append("<tr>" + "".join(f"<td>{escape(str(c))}</td>" for c in cells) + "</tr>")
    head = ["charge point", "OCPP", "SoC", "SoC wanted", "departure", "setpoint kW", "session $", "uncontrolled $",
            "flags"]
    today = (f"today ({day['date']}): ${day['cost_usd']:.2f} against ${day['uncontrolled_cost_usd']:.2f} "
             "uncontrolled") if day else "no hour yet"
    return ("<!doctype html><html><head><meta charset='utf-8'><meta http-equiv='refresh' content='10'>"
            "<title>fedcharge serve</title></head><body><h1>fedcharge serve</h1>"
            f"<p id='hour'>hour {escape(str(st['hour']))}, controller {escape(st['controller'])}</p>"
            f"<p id='site'>site power {site['power_kw']:.2f} kW, {limit}</p><p id='today'>{escape(today)}</p>"
            "<table id='charge-points'><tr>" + "".join(f"<th>{h}</th>" for h in head) + "</tr>"
            + "".join(rows) + "</table><p><a href='/status.json'>status.json</a></p></body></html>")


def _basic_auth(header: str | None) -> tuple[str | None, str | None]:
    if not header or not header.lower().startswith("basic "):
        return None, None
    try:
        user, _, password = base64.b64decode(header[6:].strip()).decode().partition(":")
    except (ValueError, UnicodeDecodeError):
        return None, None
    return user, password


class _Handlers:
    """The OCPP messages a charge point sends, for both versions (their payloads as the ``ocpp`` package passes
    them: snake_case keyword arguments)."""

    csms: CSMS
    id: str
    _call_result: Any

    def __init__(self, cp_id: str, connection: Any, csms: CSMS) -> None:
        super().__init__(cp_id, connection, response_timeout=30)  # type: ignore[call-arg]
        self.csms = csms

    async def route_message(self, raw_msg: str) -> None:
        """The ``ocpp`` package's routing, and OCPP's CallError FormatViolation for a frame that is not OCPP."""
        try:
            frame = json.loads(raw_msg)
            ok = isinstance(frame, list) and len(frame) >= 3 and frame[0] in (2, 3, 4) and isinstance(frame[1], str)
        except ValueError:
            frame, ok = None, False
        if not ok:
            uid = frame[1] if isinstance(frame, list) and len(frame) > 1 and isinstance(frame[1], str) else "-1"
            LOG.warning("%s: a frame that is not an OCPP message: %.200s", self.id, raw_msg)
            err = CallError(unique_id=uid, error_code="FormatViolation",
                            error_description="not an OCPP-J message [MessageTypeId, MessageId, ...]", error_details={})
            await self._send(err.to_json())  # type: ignore[attr-defined]
            return
        await super().route_message(raw_msg)  # type: ignore[misc]
        if frame[0] == 2:
            self.csms.kick()

    def _refuse(self, exc: Exception) -> OCPPError:
        LOG.warning("%s: refused: %s", self.id, exc)
        return PropertyConstraintViolationError(description=str(exc))

    @on("BootNotification")
    def on_boot(self, charging_station: dict[str, Any], reason: str, **_: Any) -> Any:
        LOG.info("%s: boot (%s, %s %s)", self.id, reason, charging_station.get("vendor_name"),
                 charging_station.get("model"))
        return self._call_result.BootNotification(current_time=now_iso(), interval=self.csms.heartbeat_s,
                                                  status="Accepted")

    @after("BootNotification")
    def after_boot(self, **_: Any) -> Any:
        return self.csms.reconnected(self.id)  # a coroutine: the ocpp package runs it once the answer is sent

    @on("Heartbeat")
    def on_heartbeat(self, **_: Any) -> Any:
        return self._call_result.Heartbeat(current_time=now_iso())

    @on("StatusNotification")
    def on_status(self, timestamp: str, connector_status: str, evse_id: int, connector_id: int, **_: Any) -> Any:
        try:
            self.csms.tick(timestamp)
        except SessionInputError as exc:
            raise self._refuse(exc) from None
        return self._call_result.StatusNotification()

    @on("Authorize")
    def on_authorize(self, id_token: dict[str, Any], **_: Any) -> Any:
        return self._call_result.Authorize(id_token_info={"status": "Accepted"})

    @on("TransactionEvent")
    def on_transaction_event(self, event_type: str, timestamp: str, transaction_info: dict[str, Any],
                             evse: dict[str, Any] | None = None, meter_value: list[dict[str, Any]] | None = None,
                             **_: Any) -> Any:
        try:
            self.csms.transaction_event(self.id, str(event_type), timestamp, transaction_info["transaction_id"],
                                        int((evse or {}).get("id", 1)), meter_value)
        except SessionInputError as exc:
            raise self._refuse(exc) from None
        return self._call_result.TransactionEvent()

    @on("MeterValues")
    def on_meter_values(self, evse_id: int, meter_value: list[dict[str, Any]], **_: Any) -> Any:
        try:
            self.csms.meter_values(self.id, evse_id, meter_value)
        except SessionInputError as exc:
            raise self._refuse(exc) from None
        return self._call_result.MeterValues()

    @on("NotifyEVChargingNeeds")
    def on_charging_needs(self, charging_needs: dict[str, Any], evse_id: int,
                          custom_data: dict[str, Any] | None = None, **_: Any) -> Any:
        try:
            self.csms.charging_needs(self.id, evse_id, charging_needs, custom_data or charging_needs.get("custom_data"))
        except SessionInputError as exc:
            raise self._refuse(exc) from None
        return self._call_result.NotifyEVChargingNeeds(status="Accepted")


class Served201(_Handlers, ChargePoint201):
    """An OCPP 2.0.1 charge point's connection."""


class Served21(_Handlers, ChargePoint21):
    """An OCPP 2.1 charge point's connection."""


async def run_csms(csms: CSMS, host: str, port: int, stop: asyncio.Event, ssl: Any = None,
                   ready: Any = None) -> None:
    """Serve until ``stop`` is set, then close every connection and the database."""
    from websockets.asyncio.server import serve  # the server only where one is started (tests build a CSMS bare)

    ocpp.messages.ASYNC_VALIDATION = False  # each message's schema check here: a thread hop costs more than it saves

    if csms.speed > 0:
        csms._spawn(csms.own_clock(), "the CSMS's clock")
    if csms.feed.path is not None:
        csms._spawn(csms.watch_prices(), "watching --prices")
    async with serve(csms.handle, host, port, subprotocols=cast(Any, list(PROTOCOLS)),
                     select_subprotocol=cast(Any, csms.select_subprotocol), process_request=csms.check_request, ssl=ssl,
                     ping_interval=None) as server:
        LOG.info("serving %d charge points on %s://%s:%d/<id>", len(csms.entries), "wss" if ssl else "ws", host, port)
        if ready is not None:
            ready()
        await stop.wait()
        server.close()
        await server.wait_closed()
    for task in list(csms._tasks):
        task.cancel()
    for what, got in (("a reading to its hour's profile", csms.latencies_ms),
                      ("a plug-in's charging needs to its first profile", csms.plug_in_latencies_ms)):
        if got:
            LOG.info("control latency, %s: p50 %.1f ms, p99 %.1f ms over %d steps", what, np.percentile(got, 50),
                     np.percentile(got, 99), len(got))
    csms.store.close()
    LOG.info("stopped: every connection and the database closed")

