"""The causal price forecast shared by the MPC reference and the state's ``price_forecast_source: model``.

Both use the price model (:mod:`fedcharge.prices.model`) fitted on the *training hours* of the
run's price series only (:meth:`PriceData.training_model`), so nothing about the evaluation days
leaks into a forecast; its :meth:`~fedcharge.prices.model.PriceModel.conditional_mean` uses only
prices already seen. The same fitted model generates the synthetic training days of
``prices.train_synthetic_days`` (:meth:`PriceData.synthetic_training_prices`).
"""

from __future__ import annotations

from fedcharge.prices.data import Forecaster, PriceData


def fit_training_model(prices: PriceData) -> Forecaster:
    """A fresh fit of the price model on the training hours of ``prices`` only (see
    :meth:`PriceData.training_model`, which fits once and keeps the result)."""
    return PriceData(prices.series, prices.region, prices.train_last_day_of_month, prices.day_ahead).training_model()


def training_model(prices: PriceData) -> Forecaster:
    """The training-hours price model of ``prices``, fitted once per ``PriceData`` object."""
    return prices.training_model()


def synthetic_training_prices(prices: PriceData, days: int, seed: int) -> PriceData:
    """``days`` synthetic training days of the training-hours model (:meth:`PriceData.synthetic_training_prices`)."""
    return prices.synthetic_training_prices(days, seed)
