"""The paper's train/evaluation split (docs/model.md §1): days 1..20 of each month train, the rest evaluate."""

from __future__ import annotations

import numpy as np
import pandas as pd


def train_mask(index: pd.DatetimeIndex, train_last_day_of_month: int = 20) -> np.ndarray:
    """Boolean per hour: True where the hour's local calendar day is <= ``train_last_day_of_month``.

    ``index`` must be timezone-aware local time; the day is read in that zone, so
    the 23-hour DST day keeps its 23 hours on one side of the split.
    """
    return np.asarray(index.day <= train_last_day_of_month, dtype=bool)
