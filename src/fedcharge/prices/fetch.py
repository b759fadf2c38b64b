"""Download CAISO OASIS LMPs (SingleZip API), with a file cache.

One request is ``GET {base_url}?queryname=...&startdatetime=YYYYMMDDTHH:MM-0000
&enddatetime=...&version=1&market_run_id=...&node=...&resultformat=6``; the answer
is a zip holding one CSV (or, on error, an XML file with ``ERR_DESC``).

Markets: ``DAM`` uses ``PRC_LMP`` (hourly day-ahead LMP); ``RTM`` uses
``PRC_INTVL_LMP`` (5-minute real-time LMP, averaged to hours by the reader);
``HASP`` uses ``PRC_HASP_LMP`` (15-minute, averaged to hours). OASIS allows at
most 31 days per request, so a long range is split into chunks; each chunk's CSV
is cached under ``cache_dir/oasis/`` by query, node and dates, so a second call
reads the disk and makes no request. OASIS also throttles rapid requests; live
requests are spaced ``pause_s`` seconds apart.
"""

from __future__ import annotations

import io
import time
import urllib.error
import urllib.parse
import urllib.request
from datetime import date, timedelta
from pathlib import Path

import pandas as pd

from fedcharge.prices.caiso import DEFAULT_TZ, cache_dir_default, parse_oasis_frame, read_oasis_zip_bytes
from fedcharge.prices.errors import PriceDataError

OASIS_BASE_URL = "https://oasis.caiso.com/oasisapi/SingleZip"
MARKETS = {
    "DAM": ("PRC_LMP", "DAM"),
    "RTM": ("PRC_INTVL_LMP", "RTM"),
    "HASP": ("PRC_HASP_LMP", "HASP"),
}
MAX_DAYS_PER_REQUEST = 31


def _as_date(d: str | date | pd.Timestamp, what: str) -> date:
    try:
        return pd.Timestamp(d).date()
    except (ValueError, TypeError) as exc:
        raise PriceDataError(f"{what} {d!r} is not a date (use YYYY-MM-DD)") from exc


def _utc_stamp(day: date, tz: str) -> str:
    t = pd.Timestamp(day).tz_localize(tz).tz_convert("UTC")
    return t.strftime("%Y%m%dT%H:%M-0000")


def oasis_url(base_url: str, queryname: str, market_run_id: str, node: str, start: date, end_exclusive: date,
              tz: str = DEFAULT_TZ) -> str:
    """The SingleZip URL for local days ``start`` .. ``end_exclusive`` (exclusive) at ``node``."""
    params = {
        "queryname": queryname,
        "startdatetime": _utc_stamp(start, tz),
        "enddatetime": _utc_stamp(end_exclusive, tz),
        "version": "1",
        "market_run_id": market_run_id,
        "node": node,
        "resultformat": "6",
    }
    return base_url + "?" + urllib.parse.urlencode(params, safe=":-")


def _download(url: str, timeout: float) -> bytes:
    req = urllib.request.Request(url, headers={"User-Agent": "fedcharge (python urllib)"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:
            return resp.read()
    except urllib.error.HTTPError as exc:
        hint = " (OASIS throttles rapid requests; wait and retry)" if exc.code == 429 else ""
        raise PriceDataError(f"OASIS request failed: HTTP {exc.code} {exc.reason} for {url}{hint}") from exc
    except (urllib.error.URLError, TimeoutError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        raise PriceDataError(f"cannot reach OASIS for {url}: {reason}") from exc


def fetch_oasis_lmp(
    node: str,
    start: str | date,
    end: str | date,
    market: str = "RTM",
    cache_dir: str | Path | None = None,
    base_url: str = OASIS_BASE_URL,
    *,
    tz: str = DEFAULT_TZ,
    timeout: float = 120.0,
    max_days_per_request: int = MAX_DAYS_PER_REQUEST,
    pause_s: float = 5.0,
    fill_gaps_max_h: int = 0,
) -> pd.Series:
    """Hourly LMP in $/MWh at ``node`` for the local days ``start`` .. ``end`` (both inclusive).

    Returns the series on tz-aware continuous real hours (see :mod:`fedcharge.prices.caiso`).
    Raises :class:`PriceDataError` on HTTP/network errors, OASIS error answers and
    malformed CSVs.
    """
    market = market.upper()
    if market not in MARKETS:
        raise PriceDataError(f"market {market!r} unknown; use one of {', '.join(MARKETS)}")
    queryname, run_id = MARKETS[market]
    d0, d1 = _as_date(start, "start"), _as_date(end, "end")
    if d1 < d0:
        raise PriceDataError(f"end {d1} is before start {d0}")
    if max_days_per_request < 1:
        raise PriceDataError("max_days_per_request must be >= 1")
    cdir = Path(cache_dir) if cache_dir is not None else cache_dir_default()
    odir = cdir / "oasis"
    safe_node = "".join(c if c.isalnum() or c in "-_." else "_" for c in node)

    frames: list[pd.DataFrame] = []
    last_request = None
    day = d0
    while day <= d1:
        stop = min(day + timedelta(days=max_days_per_request), d1 + timedelta(days=1))  # exclusive
        name = f"{queryname}_{run_id}_{safe_node}_{day:%Y%m%d}_{stop - timedelta(days=1):%Y%m%d}.csv"
        cached = odir / name
        if cached.is_file():
            frames.append(pd.read_csv(cached, dtype=str, keep_default_na=False, na_values=[""]))
        else:
            if last_request is not None and pause_s > 0:
                wait = pause_s - (time.monotonic() - last_request)
                if wait > 0:
                    time.sleep(wait)
            url = oasis_url(base_url, queryname, run_id, node, day, stop, tz)
            data = _download(url, timeout)
            last_request = time.monotonic()
            df = read_oasis_zip_bytes(data, source=url)
            try:
                odir.mkdir(parents=True, exist_ok=True)
                tmp = cached.with_suffix(".tmp")
                df.to_csv(tmp, index=False)
                tmp.replace(cached)
            except OSError:
                pass  # the cache is a convenience
            frames.append(df)
        day = stop
    df = pd.concat(frames, ignore_index=True)
    source = f"OASIS {queryname} {run_id} {node} {d0}..{d1}"
    s = parse_oasis_frame(df, source=source, node=node if _has_node(df) else None, tz=tz,
                          fill_gaps_max_h=fill_gaps_max_h)
    lo = pd.Timestamp(d0).tz_localize(tz)
    hi = pd.Timestamp(d1 + timedelta(days=1)).tz_localize(tz)
    s = s[(s.index >= lo) & (s.index < hi)]
    if s.empty:
        raise PriceDataError(f"{source}: no prices in the requested range")
    s.name = node
    return s


def _has_node(df: pd.DataFrame) -> bool:
    return (("NODE" in df.columns and df["NODE"].notna().any())
            or ("NODE_ID" in df.columns and df["NODE_ID"].notna().any()))


#: the header row of :func:`write_series_csv`
SERIES_CSV_HEADER = "time,price_usd_per_mwh"


def write_series_csv(series: pd.Series, path: str | Path) -> Path:
    """Write an hourly series as CSV (``time`` ISO-8601 with offset, ``price_usd_per_mwh``)."""
    path = Path(path)
    buf = io.StringIO()
    pd.DataFrame({"time": [t.isoformat() for t in series.index], "price_usd_per_mwh": series.to_numpy()}).to_csv(
        buf, index=False
    )
    path.write_text(buf.getvalue())
    return path
