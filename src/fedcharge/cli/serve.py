"""``fedcharge serve`` (the OCPP CSMS), ``fedcharge charge-point`` (simulated EVs at its charge points) and
``fedcharge hash-password`` (a charge point's password hash for the charge-point file)."""

from __future__ import annotations

import asyncio
import getpass
import logging
import signal
import ssl
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.markup import escape

from fedcharge.cli.common import console, fail, run_config
from fedcharge.config import ConfigError
from fedcharge.prices.errors import PriceDataError
from fedcharge.serve import GRACE_S

ChargePointsOpt = typer.Option(..., "--charge-points", help="the charge points allowed to connect: one id a line, "
                               "optionally its password hash and key=value defaults (docs/deployment.md)")


def _logging(verbose: bool) -> None:
    """A server's log: one plain line per event on stderr (a rich-rendered line costs ~1 ms, more than the control
    step of a session)."""
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr, force=True,
                        format="%(asctime)s %(levelname)s %(message)s")
    logging.getLogger("ocpp").setLevel(logging.DEBUG if verbose else logging.WARNING)
    logging.getLogger("websockets").setLevel(logging.WARNING)


def serve(
    run_dir: Path = typer.Argument(..., help="run directory of `fedcharge train` (its config, prices and policy)"),
    charge_points: Path = ChargePointsOpt,
    host: str = typer.Option("127.0.0.1", "--host", help="address to listen on (default: loopback only)"),
    port: int = typer.Option(9000, "--port", min=1, max=65535, help="port of ws://HOST:PORT/<charge point id>"),
    controller: str = typer.Option("policy", "--controller", help="policy | hybrid | mpc | threshold | uncontrolled"),
    site_limit_kw: Optional[float] = typer.Option(None, "--site-limit-kw", min=0.0,
                                                  help="the site's limit: the setpoints never add up to more, kW"),
    db: Optional[Path] = typer.Option(None, "--db", help="SQLite database (default: RUN_DIR/serve.sqlite)"),
    prices: Optional[Path] = typer.Option(None, "--prices", help="hourly prices the operator keeps current (a "
                                          "time,price_usd_per_mwh CSV or a CAISO file), re-read when it changes "
                                          "(default: the run's prices)"),
    speed: float = typer.Option(0.0, "--speed", min=0.0, help="the CSMS's own clock, N times real time from the "
                                "first charger timestamp, for chargers that send no hourly reading (0: the "
                                "chargers' timestamps alone; 1: real time)"),
    grace_s: float = typer.Option(GRACE_S, "--grace-s", min=0.0, help="seconds an hour's step waits for a "
                                  "charger's reading, and a plug-in for its SoC and departure, before defaults"),
    certfile: Optional[Path] = typer.Option(None, "--certfile", help="TLS certificate (wss://)"),
    keyfile: Optional[Path] = typer.Option(None, "--keyfile", help="TLS private key (wss://)"),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="log every OCPP frame"),
) -> None:
    """An OCPP 2.0.1 / 2.1 CSMS that controls each plugged-in EV every hour with the run's policy."""
    # the evaluation stack, ocpp and websockets load only for the commands that use them
    from fedcharge.evaluation.runs import load_run_prices
    from fedcharge.serve.charge_points import ChargePointsError, read_charge_points
    from fedcharge.serve.control import ServeSetup
    from fedcharge.serve.csms import CSMS, run_csms
    from fedcharge.serve.store import ServeStore

    if not run_dir.is_dir():
        fail(f"{run_dir}: no such run directory")
    if (certfile is None) != (keyfile is None):
        fail("--certfile and --keyfile go together (wss://)")
    cfg = run_config(run_dir, None)
    _logging(verbose)
    try:
        entries = read_charge_points(charge_points)
        setup = ServeSetup(cfg, load_run_prices(cfg), controller, run_dir)
        feed = setup.price_feed(prices)
        store = ServeStore(db or run_dir / "serve.sqlite")
        csms = CSMS(setup, entries, store, site_limit_kw=site_limit_kw, grace_s=grace_s, speed=speed, feed=feed)
    except (ChargePointsError, ConfigError, PriceDataError, FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    context = None
    if certfile is not None and keyfile is not None:
        context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        try:
            context.load_cert_chain(certfile, keyfile)
        except (OSError, ssl.SSLError) as exc:
            fail(f"--certfile {certfile} / --keyfile {keyfile}: {exc}")
    limit = f", site limit {site_limit_kw:g} kW" if site_limit_kw is not None else ""
    console.print(f"fedcharge serve: {escape(str(run_dir))}, controller [bold]{controller}[/], "
                  f"{len(entries)} charge points{limit}, database {escape(str(store.path))}", soft_wrap=True)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await run_csms(csms, host, port, stop, ssl=context)

    try:
        asyncio.run(main())
    except OSError as exc:
        fail(f"cannot serve on {host}:{port}: {exc.strerror or exc}")


def charge_point(
    run_dir: Path = typer.Argument(..., help="run directory whose EVs to simulate (its config and prices)"),
    charge_points: Path = ChargePointsOpt,
    url: str = typer.Option("ws://127.0.0.1:9000", "--url", help="the CSMS (its charge points at URL/<id>)"),
    ocpp: str = typer.Option("2.1", "--ocpp", help="2.1 | 2.0.1"),
    evs: Optional[int] = typer.Option(None, "--evs", min=1, help="the first N charge points of the file only"),
    password: Optional[str] = typer.Option(None, "--password", envvar="FEDCHARGE_CP_PASSWORD",
                                           help="HTTP Basic auth password of every charge point"),
    speed: float = typer.Option(0.0, "--speed", min=0.0, help="simulated hours run N times faster than real time "
                                "(0: as fast as the CSMS answers)"),
    hours: Optional[int] = typer.Option(None, "--hours", min=1, help="the week's first N hours only"),
    out: Optional[Path] = typer.Option(None, "--out", help="write the EVs' trace (charge_point_trace.csv) here"),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="log every OCPP frame"),
) -> None:
    """Simulated EVs at the charge points of a CSMS: a week of trips (simulate-week's), plug-ins and readings over
    OCPP, each hour's profile applied to the battery."""
    # as for serve: the evaluation stack, ocpp and websockets only here
    from fedcharge.evaluation.runs import load_run_prices
    from fedcharge.serve.charge_points import ChargePointsError, read_charge_points
    from fedcharge.serve.simulator import build_evs, latency_summary, run_charge_points, write_trace

    if ocpp not in ("2.1", "2.0.1"):
        fail(f"--ocpp {ocpp!r}: 2.1 or 2.0.1")
    cfg = run_config(run_dir, None)
    try:
        entries = list(read_charge_points(charge_points).values())[:evs]
        sims = build_evs(cfg, load_run_prices(cfg), entries, ocpp)
    except (ChargePointsError, ConfigError, PriceDataError, ValueError) as exc:
        fail(str(exc))
    _logging(verbose)
    console.print(f"fedcharge charge-point: {len(sims)} EVs (OCPP {ocpp}) -> {escape(url)}")
    try:
        trace = asyncio.run(run_charge_points(sims, url, password, speed, hours=hours))
    except OSError as exc:
        fail(f"cannot reach the CSMS at {url}: {exc.strerror or exc}")
    except Exception as exc:  # noqa: BLE001 - the handshake refused, the CSMS gone: one line
        fail(f"{url}: {type(exc).__name__}: {exc}")
    plugged = trace[trace.plugged]
    lat = latency_summary(sims)
    console.print(f"done: {trace['hour'].max() + 1 if len(trace) else 0} hours, {len(plugged)} hours plugged in, "
                  f"{plugged['setpoint_w'].abs().sum() / 1000.0:.1f} kWh of setpoints" + (f"; {lat}" if lat else ""))
    if out is not None:
        console.print(f"wrote {write_trace(trace, out)}")


def hash_password(
    password: Optional[str] = typer.Option(None, "--password", help="the password (default: asked for, not echoed)"),
) -> None:
    """The hash of a charge point's password, for its line of the charge-point file (no plain password is kept)."""
    from fedcharge.serve.charge_points import hash_password as make_hash  # hashlib only, kept beside its command

    pw = password if password is not None else getpass.getpass("charge point password: ")
    try:
        typer.echo(make_hash(pw))
    except ValueError as exc:
        fail(str(exc))
