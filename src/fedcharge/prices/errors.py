"""Errors and shared validation of hourly price series."""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd

HOUR_NS = 3_600_000_000_000


class PriceDataError(ValueError):
    """A price file or series is malformed: the message names the file, row/hour and problem."""


class PriceRepairWarning(UserWarning):
    """A documented repair (gap interpolation) was applied to a price series."""


def check_plausible(series: pd.Series, bounds_usd_per_mwh: tuple[float, float], source: str) -> None:
    """Refuse (:class:`PriceDataError`) a price outside ``bounds_usd_per_mwh`` ($/MWh), naming the file, the
    hours (the first few) and their values: a unit mix-up ($/kWh, ¢/kWh) or a corrupt cell, never a price."""
    lo, hi = bounds_usd_per_mwh
    values = series.to_numpy(dtype=np.float64)
    bad = np.flatnonzero((values < lo) | (values > hi))
    if bad.size:
        shown = ", ".join(f"{series.index[i]}: {values[i]:g}" for i in bad[:3])
        more = f" and {bad.size - 3} more" if bad.size > 3 else ""
        raise PriceDataError(f"{source}: {bad.size} hour(s) outside the plausible range [{lo:g}, {hi:g}] $/MWh "
                             f"(prices.plausible_usd_per_mwh): {shown}{more}")


def finalize_hourly(
    values: np.ndarray,
    times: pd.DatetimeIndex,
    *,
    source: str,
    labels: list[str] | None = None,
    fill_gaps_max_h: int = 0,
    name: str = "price",
) -> pd.Series:
    """Check and assemble an hourly series on continuous real hours.

    ``times`` are tz-aware starts of hour, one per value; ``labels`` (same length)
    describe where each value came from (e.g. ``"row 1234"``) for error messages.

    Checks, in order: NaN values (error), duplicated hours (error), start-of-hour
    alignment (error), gaps. A gap of missing hours is an error unless it is at
    most ``fill_gaps_max_h`` hours long: then it is filled by linear interpolation
    between its neighbours and reported with a :class:`PriceRepairWarning`.
    The result never holds NaN.
    """
    values = np.asarray(values, dtype=np.float64)
    if labels is None:
        labels = [str(t) for t in times]
    if len(values) == 0:
        raise PriceDataError(f"{source}: no prices")
    bad = np.flatnonzero(~np.isfinite(values))
    if len(bad):
        i = int(bad[0])
        raise PriceDataError(
            f"{source}: price missing or not a number at {labels[i]} (hour {times[i]}); "
            f"{len(bad)} such value(s)"
        )
    times = pd.DatetimeIndex(times).as_unit("ns")
    order = np.argsort(times.asi8, kind="stable")
    times = times[order]
    values = values[order]
    labels = [labels[i] for i in order]
    ns = times.asi8
    if np.any(ns % HOUR_NS):
        i = int(np.flatnonzero(ns % HOUR_NS)[0])
        raise PriceDataError(f"{source}: time {times[i]} at {labels[i]} is not the start of an hour")
    steps = np.diff(ns)
    dup = np.flatnonzero(steps == 0)
    if len(dup):
        i = int(dup[0])
        raise PriceDataError(
            f"{source}: duplicated hour {times[i]} ({labels[i]} and {labels[i + 1]}); "
            f"{len(dup)} duplicate(s)"
        )
    gaps = np.flatnonzero(steps != HOUR_NS)
    if len(gaps):
        sizes = steps[gaps] // HOUR_NS - 1
        worst = int(sizes.max())
        if worst > fill_gaps_max_h:
            i = int(gaps[np.argmax(sizes > fill_gaps_max_h)])
            n = int(steps[i] // HOUR_NS - 1)
            raise PriceDataError(
                f"{source}: gap of {n} missing hour(s) after {times[i]} ({labels[i]}), "
                f"next is {times[i + 1]} ({labels[i + 1]}); "
                f"allow filling with fill_gaps_max_h >= {n} (linear interpolation) or fix the file"
            )
        full = pd.date_range(times[0], times[-1], freq="h").as_unit("ns")
        s = pd.Series(values, index=times).reindex(full)
        s = s.interpolate(method="linear")
        warnings.warn(
            f"{source}: filled {int(sizes.sum())} missing hour(s) in {len(gaps)} gap(s) by linear "
            f"interpolation (first after {times[int(gaps[0])]})",
            PriceRepairWarning,
            stacklevel=3,
        )
        values = s.to_numpy(dtype=np.float64)
        times = full
    out = pd.Series(values, index=pd.DatetimeIndex(times, name="time"), name=name, dtype=np.float64)
    out.index.freq = None
    assert not out.isna().any()
    return out
