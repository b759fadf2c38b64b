"""``load_prices(cfg)``: the one entry point from a :class:`~fedcharge.config.PricesConfig` to :class:`PriceData`.

* ``source: caiso``: read ``cfg.path`` (workbook ``.xlsx``, OASIS ``.csv``/``.zip`` or a
  plain series CSV; see :func:`fedcharge.prices.caiso.load_caiso_series`), region ``cfg.region``.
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

from fedcharge.config import PricesConfig
from fedcharge.prices.caiso import load_caiso_series
from fedcharge.prices.data import PriceData
from fedcharge.prices.errors import PriceDataError
from fedcharge.prices.model import PriceModel, default_price_model


def load_prices(cfg: PricesConfig) -> PriceData:
    """The :class:`PriceData` that ``cfg`` (a :class:`~fedcharge.config.PricesConfig`) describes."""
    tz, train_last = cfg.timezone, int(cfg.train_last_day_of_month)
    if cfg.source == "caiso":
        if cfg.path is None:
            raise PriceDataError("prices.source is 'caiso' but prices.path is not set")
        s = load_caiso_series(cfg.path, cfg.region, tz=tz, fill_gaps_max_h=int(cfg.fill_gaps_max_h or 0))
        return PriceData(series=s, region=cfg.region, train_last_day_of_month=train_last)
    if cfg.source == "model":
        model = PriceModel.from_json(Path(cfg.model_params)) if cfg.model_params else default_price_model()
        s = model.generate(cfg.model_start, int(cfg.model_days), int(cfg.model_seed), tz)
        label = f"model:{model.label or 'custom'}:seed{cfg.model_seed}"
        return PriceData(series=s, region=label, train_last_day_of_month=train_last)
    raise PriceDataError(f"prices.source must be 'caiso' or 'model', got {cfg.source!r}")
