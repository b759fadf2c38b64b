"""``load_prices(cfg)``: the one entry point from a :class:`~fedcharge.config.PricesConfig` to :class:`PriceData`.

* ``source: caiso``: read ``cfg.path`` (workbook ``.xlsx``, OASIS ``.csv``/``.zip`` or a
  plain series CSV; see :func:`fedcharge.prices.caiso.load_caiso_series`), region ``cfg.region``.
  ``cfg.day_ahead``: the day-ahead inputs, read and aligned onto the series' hours
  (:func:`day_ahead_inputs`).
* ``source: model``: generate ``cfg.model_days`` days from ``cfg.model_start`` with seed
  ``cfg.model_seed`` from the shipped price model, or from ``cfg.model_params`` (a JSON
  file written by ``fedcharge prices fit --out``).

Each call reads (or generates) the series anew: a process that needs the prices several times
loads them once and passes the :class:`PriceData` on (it keeps what is derived from it, such as
the training-hours price model). Reading a CAISO workbook is fast after the first time, from its
parsed copy in the cache folder (:func:`fedcharge.prices.caiso.cache_dir_default`).
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from fedcharge.config import DayAheadConfig, PricesConfig
from fedcharge.prices.caiso import load_caiso_series
from fedcharge.prices.data import PriceData
from fedcharge.prices.day_ahead import align, read_day_ahead_price_proxy, read_demand_forecast
from fedcharge.prices.errors import PriceDataError, check_plausible
from fedcharge.prices.model import PriceModel, default_price_model


def load_prices(cfg: PricesConfig) -> PriceData:
    """The :class:`PriceData` that ``cfg`` (a :class:`~fedcharge.config.PricesConfig`) describes."""
    tz, train_last = cfg.timezone, int(cfg.train_last_day_of_month)
    if cfg.source == "caiso":
        if cfg.path is None:
            raise PriceDataError("prices.source is 'caiso' but prices.path is not set")
        s = load_caiso_series(cfg.path, cfg.region, tz=tz, fill_gaps_max_h=int(cfg.fill_gaps_max_h or 0))
        check_plausible(s, cfg.plausible_usd_per_mwh, f"{cfg.path} [{cfg.region}]")
        return PriceData(series=s, region=cfg.region, train_last_day_of_month=train_last,
                         day_ahead=day_ahead_inputs(cfg.day_ahead, s.index, tz) if cfg.day_ahead else None)
    if cfg.source == "model":
        model = PriceModel.from_json(Path(cfg.model_params)) if cfg.model_params else default_price_model()
        s = model.generate(cfg.model_start, int(cfg.model_days), int(cfg.model_seed), tz)
        check_plausible(s, cfg.plausible_usd_per_mwh, f"the price model {cfg.model_params or '(shipped)'}")
        label = f"model:{model.label or 'custom'}:seed{cfg.model_seed}"
        return PriceData(series=s, region=label, train_last_day_of_month=train_last)
    raise PriceDataError(f"prices.source must be 'caiso' or 'model', got {cfg.source!r}")


def day_ahead_inputs(cfg: DayAheadConfig, index: pd.DatetimeIndex, tz: str) -> pd.DataFrame:
    """The day-ahead inputs of ``cfg`` at every hour of ``index`` (columns ``demand_forecast_mw``,
    ``price_proxy_usd_per_mwh``, those set); an hour a file lacks is a :class:`PriceDataError`."""
    cols: dict[str, object] = {}
    if cfg.demand_forecast_path is not None:
        dem = read_demand_forecast(cfg.demand_forecast_path, tz=tz)
        cols["demand_forecast_mw"] = align(dem["forecast_mw"], index, source=str(cfg.demand_forecast_path),
                                           what="day-ahead demand forecast")
    if cfg.price_proxy_path is not None:
        cols["price_proxy_usd_per_mwh"] = align(read_day_ahead_price_proxy(cfg.price_proxy_path, tz=tz), index,
                                                source=str(cfg.price_proxy_path), what="day-ahead price")
    return pd.DataFrame(cols, index=index)
