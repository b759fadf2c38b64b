"""Shared test data: a synthetic, DST-correct hourly price series spanning the CAISO file's dates,
and a session source that plays given sessions."""

from __future__ import annotations

import numpy as np
import pandas as pd

from fedcharge.prices.data import PriceData

TZ = "America/Los_Angeles"


def synthetic_prices(start: str = "2017-01-01", end: str = "2017-06-20", trend: float = 1e-3) -> PriceData:
    """30 + 10 sin(2 pi h / 24) $/MWh plus ``trend`` per hour, on real hours from ``start`` to ``end``."""
    idx = pd.date_range(start, end, freq="h", tz=TZ, inclusive="left")
    vals = 30.0 + 10.0 * np.sin(2 * np.pi * np.arange(idx.size) / 24.0) + np.arange(idx.size) * trend
    return PriceData(pd.Series(vals, index=idx))


class ListSampler:
    """Session source for tests: draws one of the given sessions with the env's rng."""

    prices = None

    def __init__(self, sessions):
        self.sessions = list(sessions)

    def sample(self, rng):
        return self.sessions[int(rng.integers(len(self.sessions)))]


def paper_anxiety_soc(t, t_a, t_d, d1, d2):
    """SoC_x(t) = d_1 (exp(-d_2 (t - t_a)/(t_d - t_a)) - 1) / (exp(-d_2) - 1), paper eq. 3 written out
    directly: the reference the environments' factored form is checked against. Elementwise."""
    frac = (np.asarray(t, dtype=np.float64) - t_a) / (np.asarray(t_d, dtype=np.float64) - t_a)
    return d1 * np.expm1(-d2 * frac) / np.expm1(-np.asarray(d2, dtype=np.float64))
