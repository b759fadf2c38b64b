"""Day-ahead inputs: what a controller in CAISO knows about an operating day before it starts.

Two readers, each returning values on a tz-aware hourly DatetimeIndex stamped with the *start* of
the hour in the market's zone (``America/Los_Angeles``), as the price readers do
(:mod:`fedcharge.prices.caiso`), and :func:`align` to put them onto a price series' hours:

* :func:`read_demand_forecast`: an EIA-930 balancing-authority file (``date_time`` in UTC, hour
  *ending*; ``cleaned demand (MW)``; ``forecast demand (MW)``, the balancing authority's own
  day-ahead demand forecast). Hour-ending ``date_time`` T (UTC) is the hour that starts at T - 1 h
  UTC; the conversion goes through UTC, so the DST days come out right (23 local hours on
  2017-03-12, 25 on 2017-11-05).
* :func:`read_day_ahead_price_proxy`: an hourly day-ahead price series in the StorageVET
  time-series layout (``Datetime (he)`` ``M/D/YYYY H:MM``, hour ending, every day 24 rows, and
  ``DA Price ($/kWh)``, whose numbers are on the $/MWh scale). The file states no zone and keeps
  24 rows on the spring DST day: its clock is read as **Pacific standard time all year** (UTC-8,
  no DST). The shared 2017 file bears this out: from 2017-03-13 to 2017-06-19 its rank
  correlation with the real-time DLAP_PGAE price is 0.71 read so and 0.67 read as wall-clock
  hours (which shifts every daylight-time hour by one); before 2017-03-12 the two readings agree
  (a test checks both on the real files). Its node is not stated: it is a *proxy* for "a
  day-ahead price known the day before", never the price series itself.

What is known when (:func:`known_from`): a day-ahead value of local day D is published during day
D - 1, so it may be used from local midnight starting day D - 1 on, and not before.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from fedcharge.prices.errors import HOUR_NS, PriceDataError

DEMAND_TIME, DEMAND, DEMAND_FORECAST = "date_time", "cleaned demand (MW)", "forecast demand (MW)"
PROXY_TIME, PROXY_PRICE = "Datetime (he)", "DA Price ($/kWh)"
_MISSING = ["", "MISSING", "EMPTY"]  # how the EIA-930 files mark a value they do not have
_PROXY_CLOCK = "Etc/GMT+8"  # UTC-8 all year (POSIX sign convention: GMT+8 is eight hours *behind* UTC)


def _check_file(path: str | Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise PriceDataError(f"{path}: no such file")
    return path


def _read_csv(path: Path, columns: list[str]) -> pd.DataFrame:
    try:
        with open(path, encoding="utf-8-sig") as f:
            head = f.readline().rstrip("\r\n").split(",")
        missing = [c for c in columns if c not in head]
        if missing:
            raise PriceDataError(f"{path}: missing column(s) {missing}; found {head[:12]}")
        return pd.read_csv(path, usecols=columns, dtype=str, keep_default_na=False, na_values=_MISSING,
                           encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise PriceDataError(f"{path}: not a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise PriceDataError(f"{path}: not a readable CSV ({str(exc).strip()[:200]})") from None


def _numbers(df: pd.DataFrame, col: str, path: Path) -> np.ndarray:
    """The column as float64 (an empty cell: NaN); a cell that is not a number is an error."""
    v = pd.to_numeric(df[col], errors="coerce")
    bad = np.flatnonzero(v.isna().to_numpy() & df[col].notna().to_numpy())
    if len(bad):
        i = int(bad[0])
        raise PriceDataError(f"{path}: line {i + 2}: {col} {df[col].iloc[i]!r} is not a number")
    return v.to_numpy(dtype=np.float64)


def _hour_starts(df: pd.DataFrame, col: str, fmt: str, clock: str, tz: str, path: Path, form: str
                 ) -> pd.DatetimeIndex:
    """Column ``col`` of hour-*ending* times written as ``fmt`` on the clock of zone ``clock``, as the
    hours' starts in ``tz``, checked by :func:`_hourly`; a time that is not ``fmt`` is an error."""
    ending = pd.to_datetime(df[col], format=fmt, errors="coerce")
    bad = np.flatnonzero(ending.isna().to_numpy())
    if len(bad):
        i = int(bad[0])
        raise PriceDataError(f"{path}: line {i + 2}: {col} {df[col].iloc[i]!r} is not {form}")
    return _hourly(pd.DatetimeIndex(ending - pd.Timedelta(hours=1)).tz_localize(clock).tz_convert(tz), path, col)


def _hourly(times: pd.DatetimeIndex, path: Path, what: str) -> pd.DatetimeIndex:
    """``times`` (tz-aware) checked: whole hours, each at most once."""
    ns = times.as_unit("ns").asi8
    off = np.flatnonzero(ns % HOUR_NS)
    if len(off):
        raise PriceDataError(f"{path}: line {int(off[0]) + 2}: {what} {times[int(off[0])]} is not a whole hour")
    dup = pd.Index(ns).duplicated(keep="first")
    if dup.any():
        i = int(np.flatnonzero(dup)[0])
        first = int(np.flatnonzero(ns == ns[i])[0])
        raise PriceDataError(f"{path}: lines {first + 2} and {i + 2} are the same hour ({times[i]})")
    return times


def read_demand_forecast(path: str | Path, *, tz: str = "America/Los_Angeles") -> pd.DataFrame:
    """An EIA-930 balancing-authority CSV as columns ``demand_mw`` (cleaned) and ``forecast_mw``
    (the day-ahead demand forecast), MW, on local hour starts in ``tz``; empty, ``MISSING`` and
    ``EMPTY`` cells are NaN (:func:`align` refuses them where they are needed)."""
    path = _check_file(path)
    df = _read_csv(path, [DEMAND_TIME, DEMAND, DEMAND_FORECAST])
    start = _hour_starts(df, DEMAND_TIME, "%Y-%m-%d %H:%M:%S", "UTC", tz, path,
                         "YYYY-MM-DD HH:MM:SS (UTC, hour ending)")
    out = pd.DataFrame({"demand_mw": _numbers(df, DEMAND, path), "forecast_mw": _numbers(df, DEMAND_FORECAST, path)},
                       index=start)
    out.index.name = "time"
    return out.sort_index()


def read_day_ahead_price_proxy(path: str | Path, *, tz: str = "America/Los_Angeles") -> pd.Series:
    """A StorageVET-layout hourly day-ahead price file as $/MWh on local hour starts in ``tz``
    (its hour-ending labels read in Pacific standard time, UTC-8, all year: see the module)."""
    path = _check_file(path)
    df = _read_csv(path, [PROXY_TIME, PROXY_PRICE])
    start = _hour_starts(df, PROXY_TIME, "%m/%d/%Y %H:%M", _PROXY_CLOCK, tz, path, "M/D/YYYY H:MM (hour ending)")
    out = pd.Series(_numbers(df, PROXY_PRICE, path), index=start, name="day_ahead_price_usd_per_mwh")
    out.index.name = "time"
    return out.sort_index()


def align(values: pd.Series, index: pd.DatetimeIndex, *, source: str, what: str) -> np.ndarray:
    """``values`` at each hour of ``index`` (tz-aware hour starts, e.g. a price series'), float64.

    An hour of ``index`` the file does not hold, or holds empty, is an error naming the first such
    hour and how many there are: a gap is never filled and a misaligned file (another zone, another
    year) never silently read.
    """
    index = pd.DatetimeIndex(index)
    if index.tz is None:
        raise ValueError("align needs a timezone-aware index")
    got = values.reindex(index.tz_convert(values.index.tz) if values.index.tz is not None else index)
    arr = got.to_numpy(dtype=np.float64)
    missing = np.flatnonzero(~np.isfinite(arr))
    if len(missing):
        i = int(missing[0])
        span = f"{values.index.min()} .. {values.index.max()}" if len(values) else "no hours"
        raise PriceDataError(f"{source}: no {what} for {index[i]} ({len(missing)} of the {len(index)} hours "
                             f"needed are missing; the file covers {span})")
    return arr


def known_from(index: pd.DatetimeIndex, tz: str = "America/Los_Angeles") -> pd.DatetimeIndex:
    """For each hour of ``index``, the first instant its day-ahead value may be used: local midnight
    at the start of the day before the hour's local day (day D's values are known from D - 1 on)."""
    local = pd.DatetimeIndex(index).tz_convert(tz)
    day_before = local.tz_localize(None).normalize() - pd.Timedelta(days=1)
    return day_before.tz_localize(tz, nonexistent="shift_forward", ambiguous=False)
