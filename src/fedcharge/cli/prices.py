"""``fedcharge prices ...`` commands: fetch, fit, show.

Bad input (a malformed file, an unknown region, an HTTP error) prints a red
message and exits with code 2, never a traceback.
"""

from __future__ import annotations

from pathlib import Path
from typing import NoReturn, Optional

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from fedcharge.cli.common import OverwriteOpt, output
from fedcharge.config import PricesConfig
from fedcharge.prices.caiso import list_regions, load_caiso_series
from fedcharge.prices.data import PriceData
from fedcharge.prices.errors import PriceDataError, check_plausible
from fedcharge.prices.fetch import OASIS_BASE_URL, SERIES_CSV_HEADER, fetch_oasis_lmp, write_series_csv
from fedcharge.prices.model import PriceModel, price_stats
from fedcharge.rundir import atomic_write, write_text

app = typer.Typer(help="CAISO prices: fetch, fit the offline price model.", no_args_is_help=True)
console = Console()
err_console = Console(stderr=True)

DEFAULT_REGION = "DLAP_PGAE-APND"


def _fail(msg: str) -> NoReturn:
    err_console.print(f"[bold red]error:[/] {escape(msg)}", soft_wrap=True)
    raise typer.Exit(code=2)


def _is_price_model(path: Path) -> bool:
    try:
        PriceModel.from_json(path)
        return True
    except PriceDataError:
        return False


def _is_price_csv(path: Path) -> bool:
    with path.open("rb") as f:
        return f.readline().strip() == SERIES_CSV_HEADER.encode()


def _load(file: Path, region: str, fill_gaps: int):
    try:
        series = load_caiso_series(file, region, fill_gaps_max_h=fill_gaps)
        check_plausible(series, PricesConfig().plausible_usd_per_mwh, f"{file} [{region}]")
        return series
    except (PriceDataError, ValueError, OSError) as exc:
        _fail(str(exc))


@app.command()
def fetch(
    node: str = typer.Option(DEFAULT_REGION, help="OASIS node / LAP, e.g. DLAP_PGAE-APND"),
    start: str = typer.Option(..., help="first local day, YYYY-MM-DD"),
    end: str = typer.Option(..., help="last local day (inclusive), YYYY-MM-DD"),
    market: str = typer.Option("RTM", help="RTM (PRC_INTVL_LMP, hourly means) | DAM (PRC_LMP) | HASP"),
    cache_dir: Optional[Path] = typer.Option(None,
                                             help="cache folder (default $FEDCHARGE_CACHE or ~/.cache/fedcharge)"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="write the hourly series as CSV"),
    overwrite: bool = OverwriteOpt,
    base_url: Optional[str] = typer.Option(None, help="OASIS SingleZip URL (default the public OASIS)"),
    pause_s: float = typer.Option(5.0, help="seconds between live requests (OASIS throttles)"),
) -> None:
    """Download hourly CAISO LMPs from OASIS for a node and date range (cached)."""
    if out is not None:
        out = output(out, "price CSV", [], is_own=_is_price_csv, overwrite=overwrite)
    try:
        s = fetch_oasis_lmp(node, start, end, market=market, cache_dir=cache_dir,
                            base_url=base_url or OASIS_BASE_URL, pause_s=pause_s)
    except (PriceDataError, ValueError) as exc:
        _fail(str(exc))
    console.print(
        f"{node} {market.upper()}: {len(s)} hours {s.index[0]} .. {s.index[-1]}, "
        f"mean {s.mean():.2f} $/MWh, min {s.min():.2f}, max {s.max():.2f}"
    )
    if out is not None:
        atomic_write(out, lambda p: write_series_csv(s, p))
        console.print(f"wrote {out}")


def _stats_table(title: str, cols: dict[str, dict]) -> Table:
    t = Table(title=title)
    t.add_column("statistic")
    for name in cols:
        t.add_column(name, justify="right")
    rows = [("hours", "hours", "{:d}"), ("mean $/MWh", "mean", "{:.2f}"), ("std $/MWh", "std", "{:.2f}"),
            ("median", "median", "{:.2f}"), ("min", "min", "{:.2f}"), ("max", "max", "{:.2f}"),
            ("share < 0", "negative_share", "{:.3f}"), ("lag-1 autocorr", "lag1_autocorr", "{:.3f}"),
            ("lag-24 autocorr", "lag24_autocorr", "{:.3f}")]
    for label, key, fmt in rows:
        t.add_row(label, *[fmt.format(c[key]) for c in cols.values()])
    return t


@app.command()
def fit(
    file: Path = typer.Argument(..., help="CAISO workbook .xlsx, OASIS .csv/.zip, or a series CSV"),
    region: str = typer.Option(DEFAULT_REGION, help="region / node in the file"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="write the fitted parameters (JSON)"),
    overwrite: bool = OverwriteOpt,
    seed: int = typer.Option(0, min=0, help="seed of the check series generated from the fit"),
    fill_gaps: int = typer.Option(0, min=0, help="fill gaps up to this many hours by linear interpolation (reported)"),
) -> None:
    """Fit the price model to a file and print fitted statistics against the data."""

    if out is not None:
        out = output(out, "price-model JSON", [file], is_own=_is_price_model, overwrite=overwrite)
    s = _load(file, region, fill_gaps)
    try:
        m = PriceModel.fit(s, label=region)
    except (PriceDataError, ValueError) as exc:
        _fail(str(exc))
    days = max(2, int(np.ceil(len(s) / 24)))
    g = m.generate(s.index[0].tz_localize(None).normalize(), days, seed, str(s.index.tz))
    rs, gs = price_stats(s), price_stats(g)
    console.print(_stats_table(f"{file.name} [{region}]: data vs model (seed {seed}, {days} days)",
                               {"data": rs, "model": gs}))
    prof_err = float(np.max(np.abs(rs["profile"] - gs["profile"])))
    mprof_err = float(np.max(np.abs(rs["median_profile"] - gs["median_profile"])))
    console.print(f"hour-of-day profile: max |mean diff| {prof_err:.2f} $/MWh, max |median diff| {mprof_err:.2f} $/MWh")
    console.print(
        f"AR lags {m.ar_lags} coefs {np.round(m.ar_coefs, 3).tolist()}, daily factor AR {m.factor_ar:.3f}, "
        f"innovation df {m.innovation_df if m.innovation_df is None else round(m.innovation_df, 2)}; "
        f"spikes: {m.fitted_on.get('spike_hours')} hours > {m.spike_threshold:.1f} $/MWh above the median, "
        f"continue {m.spike_continue_prob:.2f}, mean jump {m.spike_mean:.1f} $/MWh"
    )
    if out is not None:
        write_text(out, m.to_json() + "\n")
        console.print(f"wrote {out}")


@app.command()
def show(
    file: Path = typer.Argument(..., help="CAISO workbook .xlsx, OASIS .csv/.zip, or a series CSV"),
    region: str = typer.Option(DEFAULT_REGION, help="region / node in the file"),
    train_last_day: int = typer.Option(20, help="days 1..this of each month train"),
    fill_gaps: int = typer.Option(0, min=0, help="fill gaps up to this many hours by linear interpolation (reported)"),
) -> None:
    """Summary of a price file: hours, range, statistics, train/eval split counts, regions."""

    s = _load(file, region, fill_gaps)
    pdata = PriceData(series=s, region=region, train_last_day_of_month=train_last_day)
    try:
        regions = list_regions(file)
    except (ValueError, OSError):
        regions = [region]
    st = price_stats(s)
    console.print(f"[bold]{file}[/] region {region} (file holds {len(regions)}: {', '.join(regions)})")
    console.print(f"{len(s)} hours, {s.index[0]} .. {s.index[-1]}")
    t = Table(title="split (days 1..%d of each month train)" % train_last_day)
    for c in ("split", "days", "hours", "mean $/MWh", "std $/MWh"):
        t.add_column(c, justify="right")
    for split in ("train", "eval", "all"):
        mask = pdata.split_mask(split)
        x = pdata.prices_usd_per_mwh[mask]
        t.add_row(split, str(len(pdata.days(split))), str(int(mask.sum())),
                  f"{x.mean():.2f}" if len(x) else "-", f"{x.std():.2f}" if len(x) else "-")
    console.print(t)
    short = [str(d.date()) for d in pdata.days() if len(s[s.index.normalize() == d]) != 24]
    if short:
        console.print(f"days without 24 hours (DST): {', '.join(short)}")
    console.print(_stats_table("statistics", {"data": st}))
