"""The hourly prices a CSMS controls with: the run's price series, or an operator's price file
(``fedcharge serve --prices FILE``) that is re-read whenever it changes.

An hour is a position counted in real hours from the series' first hour, so that an hour after the series' last
one has a position too: a departure beyond what the operator's file covers yet is a session like any other, its
hours priced at the last known price until the file says them (:meth:`PriceFeed.window`). A refreshed file must
start at the same hour (it may add hours and revise any); one that does not, or that cannot be read, is refused
with one line and the prices held are kept.
"""

from __future__ import annotations

import datetime
import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from fedcharge.serve.ev_session import SessionInputError, parse_time

LOG = logging.getLogger("fedcharge.serve")
HOUR = pd.Timedelta(hours=1)


class PriceFeed:
    """Hourly prices ($/MWh) on consecutive real hours from ``index[0]``; ``path`` and ``load`` (the file and its
    reader, returning a :class:`~fedcharge.prices.PriceData`): an operator's file, re-read by :meth:`refresh`."""

    def __init__(self, data: Any, path: Path | None = None, load: Callable[[Path], Any] | None = None) -> None:
        self.path, self._load = path, load
        self._stamp = self._file_stamp()
        self._take(data)

    def _take(self, data: Any) -> None:
        self.index: pd.DatetimeIndex = data.series.index
        self.prices_usd_per_mwh: np.ndarray = np.asarray(data.prices_usd_per_mwh, dtype=np.float64)
        self._start_utc = self.index[0].tz_convert("UTC")
        self._times: dict[int, pd.Timestamp] = {}

    def _file_stamp(self) -> tuple[int, int] | None:
        if self.path is None:
            return None
        try:
            st = os.stat(self.path)
        except OSError:
            return None
        return st.st_mtime_ns, st.st_size

    @property
    def known_h(self) -> int:
        """How many hours have a price (positions 0 .. known_h - 1)."""
        return int(self.prices_usd_per_mwh.size)

    def hour(self, timestamp: str | datetime.datetime | pd.Timestamp) -> int:
        """The position of the hour ``timestamp`` (ISO 8601 with a zone) falls in; refused before the first hour."""
        t = parse_time(timestamp).tz_convert("UTC").floor("h")
        h = int((t - self._start_utc) // HOUR)
        if h < 0:
            raise SessionInputError(f"timestamp {timestamp} is before the prices' first hour ({self.index[0]})")
        return h

    def time(self, h: int) -> pd.Timestamp:
        """The start of hour ``h`` in the market's zone."""
        t = self._times.get(h)
        if t is None:
            t = self._times[h] = (self._start_utc + h * HOUR).tz_convert(self.index.tz)
        return t

    def window(self, start_h: int, end_h: int) -> np.ndarray:
        """The prices of hours ``start_h`` .. ``end_h - 1`` (a copy); hours after the last known one at its price."""
        got = self.prices_usd_per_mwh[start_h:end_h]
        if got.size < end_h - start_h:
            got = np.concatenate([got, np.full(end_h - start_h - got.size, self.prices_usd_per_mwh[-1])])
        return got.copy()

    def refresh(self) -> bool:
        """Re-read the operator's file if it changed since it was read; whether the prices changed."""
        stamp = self._file_stamp()
        if self.path is None or self._load is None or stamp is None or stamp == self._stamp:
            return False
        self._stamp = stamp
        try:
            data = self._load(self.path)
        except (OSError, ValueError) as exc:  # a file being written, or a bad one: the prices held are kept
            LOG.warning("--prices %s: not read again (%s): the prices held are kept", self.path, exc)
            return False
        first = data.series.index[0]
        if first != self.index[0]:
            LOG.warning("--prices %s: it now starts at %s, not %s (a refreshed file keeps its first hour): the "
                        "prices held are kept", self.path, first, self.index[0])
            return False
        old = self.prices_usd_per_mwh
        self._take(data)
        n = min(old.size, self.known_h)
        revised = int(np.count_nonzero(old[:n] != self.prices_usd_per_mwh[:n]))
        LOG.info("--prices %s read again: %d hours to %s (%+d hours, %d revised)", self.path, self.known_h,
                 self.index[-1], self.known_h - old.size, revised)
        return self.known_h != old.size or revised > 0
