"""The price model conditioned on day-ahead inputs: an exogenous mean on top of the price model.

price_t = shift_t + p'_t, where

* shift_t = sum_j beta_{j, h(t)} z_j(t) is the part of the price the day-ahead inputs explain:
  z_j(t) is input j (the day-ahead price proxy, CAISO's day-ahead demand forecast, ...) as its
  deviation from its training-hours mean for the hour's (weekday / weekend, local hour), in units
  of its training-hours standard deviation of those deviations; beta_{j, h} is fitted per local
  hour h by ridge least squares on the training hours, against the price's deviation from the
  price model's profile (clipped at +-100 $/MWh so that a handful of spikes do not set the slope);
* p'_t = price_t - shift_t follows the price model (:mod:`fedcharge.prices.model`) fitted on the
  training hours of the adjusted series: profile, hourly AR residual, daily factor, spikes.

A forecast made at hour t (prices up to psi_t known) is the price model's conditional mean of p'
given p' up to t, plus shift_h for every horizon hour h whose day-ahead inputs are known at t
(:func:`fedcharge.prices.day_ahead.known_from`: day D's from the start of D - 1); an hour whose
inputs are not yet known, or not in the inputs at all, gets shift 0 (the inputs' training mean).
The class has the price model's forecasting interface (``conditional_mean``,
``rolling_conditional_mean``, ``sample_paths``, ``timezone``), so the MPC reference and the
state's forecast features use it unchanged. Only training hours enter the fit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from fedcharge.prices.day_ahead import known_from
from fedcharge.prices.model import PriceModel, hour_features

RIDGE = 1.0  # ridge penalty on the standardised inputs' slopes (per local hour; ~120 training days each)
CLIP_USD_PER_MWH = 100.0  # the fit's target is clipped here: spikes do not set the slopes


@dataclass(frozen=True, eq=False)  # arrays and a frame: compared by identity, never hashed by value
class DayAheadPriceModel:
    """The fitted model bound to one set of inputs (those of the series it forecasts).

    Attributes:
        base: the price model of the adjusted prices p' (fitted on training hours).
        beta: (J, 24) slope of input j at local hour h, $/MWh per standard deviation.
        input_profile: (J, 2, 24) training-hours mean of each input by (weekday / weekend, hour).
        input_scale: (J,) training-hours standard deviation of each input's deviation.
        inputs: the inputs on tz-aware hour starts, one column per input (names: ``columns``).
    """

    base: PriceModel
    beta: np.ndarray
    input_profile: np.ndarray
    input_scale: np.ndarray
    inputs: pd.DataFrame
    columns: tuple[str, ...]

    @property
    def timezone(self) -> str:
        return self.base.timezone

    @property
    def label(self) -> str:
        return f"{self.base.label} + day-ahead {', '.join(self.columns)}"

    # ------------------------------------------------------------------ fit
    @classmethod
    def fit(cls, series: pd.Series, usable: np.ndarray, inputs: pd.DataFrame, *,
            label: str = "") -> "DayAheadPriceModel":
        """Fit on the hours of ``series`` ($/MWh, consecutive tz-aware hours) where ``usable`` (the
        training hours); ``inputs`` holds every input at every hour of ``series`` (aligned)."""
        usable = np.asarray(usable, dtype=bool)
        idx = pd.DatetimeIndex(series.index)
        cols = tuple(str(c) for c in inputs.columns)
        x = inputs.reindex(idx).to_numpy(dtype=np.float64).T  # (J, H)
        if not np.all(np.isfinite(x[:, usable])):
            raise ValueError("day-ahead inputs missing at training hours (align them onto the price series first)")
        p = series.to_numpy(dtype=np.float64)
        plain = PriceModel.fit(pd.Series(np.where(usable, p, 0.0), index=idx), usable=usable)
        hour, week = hour_features(idx, plain.timezone)
        prof = np.zeros((len(cols), 2, 24))
        for j in range(len(cols)):
            for w in (0, 1):
                for h in range(24):
                    m = usable & (week == w) & (hour == h)
                    prof[j, w, h] = x[j, m].mean() if m.any() else x[j, usable].mean()
        dev = x - prof[:, week, hour]
        scale = np.array([max(float(dev[j, usable].std()), 1e-9) for j in range(len(cols))])
        z = dev / scale[:, None]
        y = np.clip(p - plain._profile_at(idx), -CLIP_USD_PER_MWH, CLIP_USD_PER_MWH)
        beta = np.zeros((len(cols), 24))
        for h in range(24):
            m = usable & (hour == h)
            if m.sum() < len(cols) + 2:
                continue
            Z = z[:, m].T
            beta[:, h] = np.linalg.solve(Z.T @ Z + RIDGE * np.eye(len(cols)), Z.T @ y[m])
        shift = np.einsum("jh,jh->h", beta[:, hour], z)
        adjusted = pd.Series(np.where(usable, p - shift, 0.0), index=idx, name=series.name)
        base = PriceModel.fit(adjusted, usable=usable, label=label or "day-ahead adjusted prices")
        return cls(base=base, beta=beta, input_profile=prof, input_scale=scale,
                   inputs=inputs.copy(), columns=cols)

    def with_inputs(self, inputs: pd.DataFrame) -> "DayAheadPriceModel":
        """The same fitted model bound to other inputs (e.g. those of synthetic training days)."""
        missing = [c for c in self.columns if c not in inputs.columns]
        if missing:
            raise ValueError(f"inputs lack the model's column(s) {missing}")
        return DayAheadPriceModel(self.base, self.beta, self.input_profile, self.input_scale,
                                  inputs[list(self.columns)].copy(), self.columns)

    # ------------------------------------------------------------------ synthetic days
    def generate(self, start: str | pd.Timestamp, days: int, seed: int,
                 source_days: Sequence[pd.Timestamp] | pd.DatetimeIndex) -> tuple[pd.Series, pd.DataFrame]:
        """``days`` local days of prices with their day-ahead inputs, from local midnight of ``start``.

        Each generated day takes the inputs of one day drawn (seeded, with replacement) from
        ``source_days`` (local midnights of days of :attr:`inputs`, e.g. the training days) of the
        same kind (weekday / weekend), hour of day by hour of day (a 23- or 25-hour day borrows
        its neighbouring hour); its prices are p' generated by :attr:`base` plus the shift of those
        inputs, clipped to the base model's [floor, cap]. Returns (prices, inputs) on the same hours.
        """
        adjusted = self.base.generate(start, int(days), seed=int(seed))
        idx = pd.DatetimeIndex(adjusted.index)
        local = self.inputs.copy()
        local.index = pd.DatetimeIndex(local.index).tz_convert(self.timezone)
        src = pd.DatetimeIndex(source_days).tz_convert(self.timezone)
        by_kind = {w: [d for d in src if (d.day_of_week >= 5) == bool(w)] for w in (0, 1)}
        if not by_kind[0] and not by_kind[1]:
            raise ValueError("no source days to draw day-ahead inputs from")
        rng = np.random.default_rng([int(seed), 0xDA])
        table = {}
        for d, rows in local.groupby(local.index.tz_localize(None).normalize()):
            table[d] = rows.to_numpy(dtype=np.float64), np.asarray(pd.DatetimeIndex(rows.index).hour)
        out = np.empty((len(idx), len(self.columns)))
        day_of = idx.tz_localize(None).normalize()
        for d in pd.unique(day_of):
            sel = np.flatnonzero(day_of == d)
            kind = int(pd.Timestamp(d).day_of_week >= 5)
            pool = by_kind[kind] or by_kind[1 - kind]
            vals, hours = table[pool[int(rng.integers(len(pool)))].tz_localize(None).normalize()]
            for i in sel:
                h = idx[i].hour
                out[i] = vals[int(np.argmin(np.abs(hours - h)))]  # the same hour, or its neighbour on a DST day
        inputs = pd.DataFrame(out, index=idx, columns=list(self.columns))
        bound = self.with_inputs(inputs)
        prices = np.clip(adjusted.to_numpy() + bound.shift(idx), self.base.floor, self.base.cap)
        return pd.Series(prices, index=idx, name=adjusted.name), inputs

    # ------------------------------------------------------------------ the exogenous mean
    def shift(self, index: pd.DatetimeIndex) -> np.ndarray:
        """shift_t ($/MWh) at each hour of ``index``; 0 where the inputs do not cover the hour."""
        index = pd.DatetimeIndex(index)
        x = self.inputs.reindex(index).to_numpy(dtype=np.float64).T  # (J, H), NaN where not covered
        hour, week = hour_features(index, self.timezone)
        z = (x - self.input_profile[:, week, hour]) / self.input_scale[:, None]
        out = np.einsum("jh,jh->h", self.beta[:, hour], np.nan_to_num(z, nan=0.0))
        out[~np.all(np.isfinite(x), axis=0)] = 0.0
        return out

    def _known_shift(self, index: pd.DatetimeIndex, origin: pd.Timestamp) -> np.ndarray:
        """:meth:`shift` of the hours whose inputs are known at the start of hour ``origin``, else 0."""
        s = self.shift(index)
        s[np.asarray(known_from(index, self.timezone) > origin)] = 0.0
        return s

    # ------------------------------------------------------------------ the price model's forecasting interface
    def conditional_mean(self, history_prices, history_index: pd.DatetimeIndex | None,
                         horizon_index: pd.DatetimeIndex) -> np.ndarray:
        """:meth:`PriceModel.conditional_mean` of p' plus the known shift of each horizon hour."""
        horizon_index = pd.DatetimeIndex(horizon_index)
        hist = np.asarray(history_prices, dtype=np.float64).ravel()
        if history_index is None:
            history_index = pd.date_range(end=horizon_index[0] - pd.Timedelta(hours=1), periods=len(hist), freq="h")
        history_index = pd.DatetimeIndex(history_index)
        if len(hist) == 0:
            return self.base.conditional_mean(hist, history_index, horizon_index)
        adj = hist - self.shift(history_index)
        mean = self.base.conditional_mean(adj, history_index, horizon_index)
        return mean + self._known_shift(horizon_index, history_index[-1])

    def rolling_conditional_mean(self, prices, index: pd.DatetimeIndex, first: int, steps: int,
                                 horizon: int) -> np.ndarray:
        """:meth:`PriceModel.rolling_conditional_mean` of p', plus for origin j the known shift (at
        hour ``first + j``) of its horizon hours: shape (steps, horizon)."""
        index = pd.DatetimeIndex(index)
        n_hist = int(first) + int(steps)
        idx = index[: n_hist + int(horizon)]
        s = self.shift(idx)
        kf = np.asarray(known_from(idx, self.timezone).as_unit("ns").asi8)
        at = np.asarray(idx.as_unit("ns").asi8)
        x = np.asarray(prices, dtype=np.float64).ravel()[:n_hist] - s[:n_hist]
        out = self.base.rolling_conditional_mean(x, idx, first, steps, horizon)
        for j in range(int(steps)):
            t = int(first) + j
            fut = slice(t + 1, t + 1 + int(horizon))
            out[j] += np.where(kf[fut] <= at[t], s[fut], 0.0)
        return out

    def sample_paths(self, history_prices, history_index: pd.DatetimeIndex | None,
                     horizon_index: pd.DatetimeIndex, num_paths: int, rng: np.random.Generator,
                     centre=None) -> np.ndarray:
        """:meth:`PriceModel.sample_paths` of p' plus the known shift: shape (num_paths, horizon).
        ``centre`` (the paths' centre, on the price scale) is passed on less that shift."""
        horizon_index = pd.DatetimeIndex(horizon_index)
        hist = np.asarray(history_prices, dtype=np.float64).ravel()
        if history_index is None:
            history_index = pd.date_range(end=horizon_index[0] - pd.Timedelta(hours=1), periods=len(hist), freq="h")
        history_index = pd.DatetimeIndex(history_index)
        known = self._known_shift(horizon_index, history_index[-1]) if len(hist) else np.zeros(len(horizon_index))
        adj = hist - self.shift(history_index) if len(hist) else hist
        c = None if centre is None else np.asarray(centre, dtype=np.float64) - known
        return self.base.sample_paths(adj, history_index, horizon_index, num_paths, rng, centre=c) + known[None, :]
