"""Electricity prices: CAISO readers, the train/eval split, fetching, and the fitted price model."""

from fedcharge.prices.caiso import list_regions, load_caiso_series, read_caiso_workbook, read_oasis_lmp_csv
from fedcharge.prices.data import PriceData
from fedcharge.prices.errors import PriceDataError, PriceRepairWarning
from fedcharge.prices.model import PriceModel, default_price_model, price_stats
from fedcharge.prices.source import load_prices
from fedcharge.prices.split import train_mask

__all__ = [
    "PriceData",
    "PriceDataError",
    "PriceModel",
    "PriceRepairWarning",
    "default_price_model",
    "list_regions",
    "load_caiso_series",
    "load_prices",
    "price_stats",
    "read_caiso_workbook",
    "read_oasis_lmp_csv",
    "train_mask",
]
