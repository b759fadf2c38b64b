"""The hourly price series the environment and samplers draw from, with its split."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from fedcharge.prices.day_ahead_model import DayAheadPriceModel
from fedcharge.prices.model import PriceModel
from fedcharge.prices.split import train_mask

#: what forecasts the prices of a series: the price model, or the price model conditioned on the
#: series' day-ahead inputs (both have ``conditional_mean``, ``rolling_conditional_mean``,
#: ``sample_paths`` and ``timezone``)
Forecaster = PriceModel | DayAheadPriceModel


@dataclass(frozen=True)
class PriceData:
    """An hourly price series in $/MWh on continuous real hours, with the train/eval split.

    Attributes:
        series: float64 Series on a timezone-aware hourly DatetimeIndex (start of
            hour, local time). Consecutive entries are consecutive real hours
            (the DST spring-forward day has 23 entries). Never NaN.
        region: the CAISO node/LAP name, or a label for a generated series.
        train_last_day_of_month: days 1..this of each month are training days.
        day_ahead: the day-ahead inputs known before each day (:mod:`fedcharge.prices.day_ahead`), one
            column per input, on exactly the series' hours, never NaN; None: none.

    What is derived from the series and costly (the price model fitted on its training hours,
    synthetic training days drawn from that model) is computed once and kept by the object:
    :meth:`training_model`, :meth:`synthetic_training_prices`.
    """

    series: pd.Series
    region: str = ""
    train_last_day_of_month: int = 20
    day_ahead: pd.DataFrame | None = None
    is_train: np.ndarray = field(init=False, repr=False)
    _derived: dict[Any, Any] = field(init=False, repr=False, compare=False, default_factory=dict)

    def __post_init__(self) -> None:
        s = self.series
        if not isinstance(s.index, pd.DatetimeIndex) or s.index.tz is None:
            raise ValueError("PriceData.series needs a timezone-aware DatetimeIndex")
        if s.isna().any():
            raise ValueError("PriceData.series contains NaN")
        if len(s) > 1:
            steps = np.diff(s.index.as_unit("ns").asi8)
            if not np.all(steps == 3_600_000_000_000):
                bad = int(np.flatnonzero(steps != 3_600_000_000_000)[0])
                raise ValueError(
                    f"PriceData.series is not on consecutive real hours: {s.index[bad]} -> {s.index[bad + 1]}"
                )
        object.__setattr__(self, "is_train", train_mask(s.index, self.train_last_day_of_month))
        da = self.day_ahead
        if da is not None:
            if not da.index.equals(s.index) or da.shape[1] == 0:
                raise ValueError("PriceData.day_ahead must hold one or more inputs on exactly the series' hours")
            if not np.all(np.isfinite(da.to_numpy(dtype=np.float64))):
                raise ValueError("PriceData.day_ahead holds NaN or inf")

    @property
    def prices_usd_per_mwh(self) -> np.ndarray:
        """shape (H,) float64."""
        return self.series.to_numpy(dtype=np.float64)

    @property
    def train_mean_usd_per_mwh(self) -> float:
        return float(self.prices_usd_per_mwh[self.is_train].mean())

    @property
    def train_std_usd_per_mwh(self) -> float:
        return float(self.prices_usd_per_mwh[self.is_train].std())

    def train_profile_usd_per_mwh(self) -> np.ndarray:
        """Mean training-hour price by (weekday / weekend, local hour), shape (2, 24).

        A causal price forecast from training data only (row 0: Mon..Fri, row 1: Sat, Sun);
        an hour never seen in training takes the training mean.
        """
        idx = self.series.index[self.is_train]
        p = self.prices_usd_per_mwh[self.is_train]
        weekend = (idx.day_of_week >= 5).astype(int)
        out = np.full((2, 24), p.mean() if p.size else 0.0)
        sums = np.zeros((2, 24))
        counts = np.zeros((2, 24))
        np.add.at(sums, (weekend, idx.hour), p)
        np.add.at(counts, (weekend, idx.hour), 1)
        seen = counts > 0
        out[seen] = sums[seen] / counts[seen]
        return out

    def split_mask(self, split: str) -> np.ndarray:
        """Boolean per hour for ``"train"``, ``"eval"`` or ``"all"``."""
        if split == "train":
            return self.is_train
        if split == "eval":
            return ~self.is_train
        if split == "all":
            return np.ones(len(self.series), dtype=bool)
        raise ValueError(f"split must be 'train', 'eval' or 'all', got {split!r}")

    def days(self, split: str = "all") -> list[pd.Timestamp]:
        """Local calendar days (midnight, tz-aware) whose hours fall in ``split``."""
        idx = self.series.index[self.split_mask(split)]
        return sorted(set(idx.normalize()))

    # ------------------------------------------------------------------ derived, kept by the object
    def training_model(self) -> Forecaster:
        """The price model fitted on this series' training hours only (fitted once per object);
        with :attr:`day_ahead` inputs, the price model conditioned on them
        (:class:`~fedcharge.prices.day_ahead_model.DayAheadPriceModel`, also fitted on the
        training hours only).

        :meth:`PriceModel.fit` needs consecutive hours, so the evaluation hours stay in the series,
        zeroed and passed as not ``usable``: the fit takes no statistic from them (no profile cell,
        AR row, factor day or spike count), and no evaluation price enters the model.
        """
        if "training_model" not in self._derived:
            train = np.asarray(self.is_train, dtype=bool)
            label = f"{self.region or 'prices'} (training hours)"
            if self.day_ahead is not None:
                self._derived["training_model"] = DayAheadPriceModel.fit(self.series, train, self.day_ahead,
                                                                         label=label)
            else:
                x = np.where(train, self.prices_usd_per_mwh, 0.0)
                self._derived["training_model"] = PriceModel.fit(
                    pd.Series(x, index=self.series.index, name=self.region or "train"), usable=train, label=label)
        model: Forecaster = self._derived["training_model"]
        return model

    def prices_only(self) -> "PriceData":
        """This series without its day-ahead inputs (itself where it has none; kept by the object)."""
        if self.day_ahead is None:
            return self
        if "prices_only" not in self._derived:
            self._derived["prices_only"] = PriceData(self.series, self.region, self.train_last_day_of_month)
        out: PriceData = self._derived["prices_only"]
        return out

    def synthetic_training_prices(self, days: int, seed: int) -> "PriceData":
        """``days`` days generated by :meth:`training_model`, every day a training day, starting on
        the first day of this series; same ``days`` and ``seed``, same series (kept by the object).

        With :attr:`day_ahead` inputs, each synthetic day carries the inputs of a training day drawn
        for it (:meth:`DayAheadPriceModel.generate`), and the synthetic series' :meth:`training_model`
        is the same fitted model bound to those inputs (not a fit on synthetic prices)."""
        if days < 1:
            raise ValueError(f"synthetic training days must be >= 1, got {days}")
        key = ("synthetic", int(days), int(seed))
        if key not in self._derived:
            model = self.training_model()
            start = self.series.index[0].tz_convert(model.timezone).strftime("%Y-%m-%d")
            region = f"synthetic ({self.region or 'prices'} training-hours model)"
            if isinstance(model, DayAheadPriceModel):
                series, inputs = model.generate(start, int(days), int(seed), source_days=self.days("train"))
                out = PriceData(series, region=region, train_last_day_of_month=31, day_ahead=inputs)
                out._derived["training_model"] = model.with_inputs(inputs)
            else:
                out = PriceData(model.generate(start, int(days), seed=int(seed)), region=region,
                                train_last_day_of_month=31)
            self._derived[key] = out
        result: PriceData = self._derived[key]
        return result
