"""Causal price forecasts for the planners: psi_{t+1} .. psi_{t_d - 1} from the prices up to psi_t only.

:class:`ModelForecaster` is the MPC's forecast (the training-hours price model's conditional mean, optionally
blended with yesterday's same-hour prices, :func:`persistence_forecast`); the hybrid controller and its training
use the same one.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from fedcharge.prices.data import Forecaster, PriceData
from fedcharge.session import Session


def fit_forecast_model(prices: PriceData) -> Forecaster:
    """The price model fitted on the training hours of ``prices`` only (:meth:`PriceData.training_model`)."""
    return prices.training_model()


class ModelForecaster:
    """psi_{t+1} .. psi_{t_d - 1}: the model's conditional mean given the prices up to psi_t only.

    A session's forecasts, one per hour, are computed together at its first step
    (``model.rolling_conditional_mean``, each hour's from its own past only). Sessions
    without a ``start_time`` (not tied to a date) get a flat forecast: the mean of the
    known prices of the last 24 h.
    """

    def __init__(self, model: Any, persistence_weight: float = 0.0) -> None:
        if not 0.0 <= persistence_weight <= 1.0:
            raise ValueError(f"persistence_weight must be in [0, 1], got {persistence_weight}")
        self.model = model
        self.persistence_weight = float(persistence_weight)
        self._tz = model.timezone
        self._key: tuple[str, int, int, int] | None = None
        self._index: pd.DatetimeIndex | None = None
        self._table_key: tuple[Any, ...] | None = None
        self._table = np.empty((0, 0))

    def _hours(self, session: Session) -> pd.DatetimeIndex:
        key = (session.start_time, session.arrival_h, session.departure_h, session.history_h)
        if key != self._key:
            t_a = pd.Timestamp(session.start_time)
            t_a = t_a.tz_localize(self._tz) if t_a.tzinfo is None else t_a.tz_convert(self._tz)
            self._index = pd.date_range(t_a - pd.Timedelta(hours=session.history_h),
                                        periods=session.prices_usd_per_mwh.size, freq="h")
            self._key = key
        return self._index

    def _session_table(self, session: Session) -> np.ndarray:
        """Every forecast of a session at once, shape (T, T - 1): row k is the conditional mean of the next
        T - 1 hours given the prices up to psi_t, t = t_a + k (``model.rolling_conditional_mean``: one
        filtering pass for the session instead of one per hour; each row sees only its own past)."""
        key = (session.start_time, session.arrival_h, session.departure_h, session.history_h,
               session.prices_usd_per_mwh.tobytes())
        if key != self._table_key:
            n, T = session.history_h, session.duration_h
            start = self._hours(session)[0]
            hours = pd.date_range(start, periods=n + T + max(T - 1, 1), freq="h")
            self._table = np.asarray(self.model.rolling_conditional_mean(
                session.prices_usd_per_mwh, hours, n, T, max(T - 1, 1)), dtype=np.float64)
            self._table_key = key
        return self._table

    def __call__(self, session: Session, k: int) -> np.ndarray:
        T, n = session.duration_h, session.history_h
        horizon = T - k - 1
        known = session.prices_usd_per_mwh[: n + k + 1]
        if horizon <= 0:
            return np.empty(0)
        if not session.start_time:
            return np.full(horizon, float(np.mean(known[-24:])))
        mean = self._session_table(session)[k, :horizon]
        w = self.persistence_weight
        return mean if w == 0.0 else (1.0 - w) * mean + w * persistence_forecast(known, horizon, mean)


def persistence_forecast(known: np.ndarray, horizon: int, fallback: np.ndarray) -> np.ndarray:
    """psi_{t+j}, j = 1 .. horizon, forecast by the latest known price of the same hour of day:
    psi_{t+j-24} for j <= 24, psi_{t+j-48} beyond; ``fallback[j-1]`` where that hour is not in
    ``known`` (the prices up to psi_t, its last entry)."""
    t = known.size - 1
    j = np.arange(1, horizon + 1)
    i = t + j - np.where(j <= 24, 24, 48)
    ok = (i >= 0) & (i <= t)
    out = np.asarray(fallback, dtype=np.float64).copy()
    out[ok] = known[i[ok]]
    return out
