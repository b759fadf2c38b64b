"""``load_prices(cfg)``: the one entry point from a :class:`~fedcharge.config.PricesConfig` to :class:`PriceData`.

* ``source: caiso``: read ``cfg.path`` (workbook ``.xlsx``, OASIS ``.csv``/``.zip`` or a
  plain series CSV; see :func:`fedcharge.prices.caiso.load_caiso_series`), region ``cfg.region``.
* ``source: model``: generate ``cfg.model_days`` days from ``cfg.model_start`` with seed
  ``cfg.model_seed`` from the shipped price model, or from ``cfg.model_params`` (a JSON
  file written by ``fedcharge prices fit --out``).

Results are memoised by the config's values (and the files' size and mtime), since
the environment factory calls this once per agent; treat the returned series as
read-only.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from fedcharge.prices.caiso import load_caiso_series
from fedcharge.prices.data import PriceData
from fedcharge.prices.errors import PriceDataError
from fedcharge.prices.model import PriceModel, default_price_model


def _file_key(p: Path | None) -> tuple:
    if p is None:
        return (None,)
    p = Path(p)
    try:
        st = p.stat()
        return (str(p.resolve()), st.st_size, st.st_mtime_ns)
    except OSError:
        return (str(p), None, None)


def _key(cfg) -> tuple:
    return (
        cfg.source,
        _file_key(cfg.path) if cfg.source == "caiso" else None,
        cfg.region if cfg.source == "caiso" else None,
        _file_key(cfg.model_params) if cfg.source == "model" else None,
        cfg.model_start, int(cfg.model_days), int(cfg.model_seed),
        int(cfg.train_last_day_of_month), cfg.timezone,
        int(getattr(cfg, "fill_gaps_max_h", 0) or 0),
    )


@lru_cache(maxsize=32)
def _load(key: tuple, source: str, path: str | None, region: str, model_params: str | None, model_start: str,
          model_days: int, model_seed: int, train_last: int, tz: str, fill_gaps: int) -> PriceData:
    if source == "caiso":
        if path is None:
            raise PriceDataError("prices.source is 'caiso' but prices.path is not set")
        s = load_caiso_series(path, region, tz=tz, fill_gaps_max_h=fill_gaps)
        return PriceData(series=s, region=region, train_last_day_of_month=train_last)
    if source == "model":
        model = PriceModel.from_json(Path(model_params)) if model_params else default_price_model()
        s = model.generate(model_start, model_days, model_seed, tz)
        label = f"model:{model.label or 'custom'}:seed{model_seed}"
        return PriceData(series=s, region=label, train_last_day_of_month=train_last)
    raise PriceDataError(f"prices.source must be 'caiso' or 'model', got {source!r}")


def load_prices(cfg) -> PriceData:
    """The :class:`PriceData` a :class:`~fedcharge.config.PricesConfig` describes (memoised)."""
    fill = int(getattr(cfg, "fill_gaps_max_h", 0) or 0)
    return _load(
        _key(cfg), cfg.source, str(cfg.path) if cfg.path is not None else None, cfg.region,
        str(cfg.model_params) if cfg.model_params is not None else None, cfg.model_start,
        int(cfg.model_days), int(cfg.model_seed), int(cfg.train_last_day_of_month), cfg.timezone, fill,
    )


load_prices.cache_clear = _load.cache_clear  # type: ignore[attr-defined]
