"""Electricity prices: CAISO readers, the train/eval split, fetching, and the fitted price model."""

from fedcharge.prices.data import PriceData
from fedcharge.prices.split import train_mask

__all__ = ["PriceData", "train_mask"]
