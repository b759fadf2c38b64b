"""The offline price model: a small generative model of hourly prices, fitted from any series.

    price_t = clip( m[w_t, h_t] + e_t + J_t ,  floor, cap )

* ``m[w, h]``: mean profile by day type ``w`` (0 weekday, 1 weekend) and local
  hour of day ``h`` (start of hour, 0..23), fitted on the spike-free base series.
* ``e_t``: residual, an autoregression on the lags ``ar_lags`` (default 1, 2 and
  24: hourly persistence and day-to-day persistence),
  ``e_t = sum_k a_k e_{t-k} + sigma[h_t] * z_t`` with an hour-of-day innovation
  scale and ``z_t`` Student-t of ``innovation_df`` degrees of freedom scaled to
  unit variance (Gaussian when ``innovation_df`` is None). Negative prices come
  out of this part naturally (the midday solar trough is low and volatile).
* ``J_t``: upward price spikes. A spike starts in hour ``h`` with probability
  ``spike_start_prob[h]`` and continues into the next hour with probability
  ``spike_continue_prob`` (spikes cluster); each spike hour adds an independent
  lognormal jump ``exp(N(spike_log_mu, spike_log_sigma^2))`` $/MWh.
* ``floor``/``cap``: the CAISO 2017 bid floor and cap (-150 / 1000 $/MWh).

Fitting: spikes are hours whose price exceeds the hour's median (by day type)
by more than ``spike_k`` robust standard deviations (1.4826 * MAD of the
residual); the base series is the price with spike hours linearly interpolated
from their neighbours, and the jump is the price minus that base. The profile
is the mean of the base by cell, the AR coefficients are least squares on the
hours where neither target nor lags is a spike, the innovation scale per hour
is the std of the AR residuals, the Student-t degrees of freedom follow from
their excess kurtosis (method of moments), the spike probabilities are counts
shrunk towards the all-hours rate, and the jump distribution is the lognormal
maximum-likelihood fit of the jumps. ``fit(..., usable=mask)`` takes every one of
these statistics from the usable hours only; the other hours merely keep the
series consecutive (how the training-hours model of a run is fitted with the
evaluation days held out).

Time convention: like every series in fedcharge, tz-aware continuous real
hours stamped at the start of the hour; :meth:`PriceModel.generate` produces 23
hours on the spring DST day and 25 on the fall-back day.
"""

from __future__ import annotations

import functools
import json
from importlib import resources
from pathlib import Path
from typing import Optional

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, field_validator

from fedcharge.prices.errors import PriceDataError


def lfilter(b: list[float], a: np.ndarray | list[float], x: np.ndarray, axis: int = -1) -> np.ndarray:
    """The all-pole filter ``scipy.signal.lfilter([1.0], a, x, axis)`` (``a[0] = 1``), bit for bit.

    y[n] = x[n] + z[n] with z[n] = (...((-a[p] y[n-p]) - a[p-1] y[n-p+1]) ...) - a[1] y[n-1], the
    terms of zero coefficients left out: the order in which scipy's direct form II transposed adds
    them, so the result is the same to the last bit (a test compares them). Written out because
    ``scipy.signal`` takes ~0.7 s to import in every process that builds a price series (each
    training client); the AR lags here are few (1, 2 and 24), so the loop is cheap: ~1 ms for
    5,000 hours, and one vector operation per hour for a batch of paths.
    """
    if list(b) != [1.0]:
        raise ValueError(f"lfilter here is the all-pole filter, b = [1.0]; got b = {list(b)}")
    coefs = np.asarray(a, dtype=float)
    if coefs.ndim != 1 or coefs.size == 0 or coefs[0] != 1.0:
        raise ValueError(f"lfilter needs a[0] = 1 (a normalised AR polynomial); got a = {coefs.tolist()}")
    terms = [(k, float(coefs[k])) for k in range(coefs.size - 1, 0, -1) if coefs[k] != 0.0]  # longest lag first
    xs = np.moveaxis(np.asarray(x, dtype=float), axis, -1)
    if xs.ndim == 1:
        out = xs.tolist()  # Python floats: the same IEEE double arithmetic, without numpy's per-element cost
        for n in range(len(out)):
            acc = 0.0
            for k, ak in terms:
                if n >= k:
                    acc = acc - ak * out[n - k]
            out[n] = out[n] + acc
        return np.asarray(out)
    y = xs.copy()
    for n in range(y.shape[-1]):
        acc_v = np.zeros(y.shape[:-1])
        for k, ak in terms:
            if n >= k:
                acc_v = acc_v - ak * y[..., n - k]
        y[..., n] = y[..., n] + acc_v
    return np.moveaxis(y, -1, axis)

DEFAULT_PARAMS_RESOURCE = "price_model_dlap_pgae_2017.json"
_HOUR = pd.Timedelta(hours=1)


def hour_features(index: pd.DatetimeIndex, tz: str) -> tuple[np.ndarray, np.ndarray]:
    idx = index.tz_convert(tz) if index.tz is not None else index.tz_localize(tz)
    return np.asarray(idx.hour, dtype=np.int64), np.asarray(idx.day_of_week >= 5, dtype=np.int64)


class PriceModel(BaseModel):
    """Fitted parameters of the price model (see the module docstring). All prices in $/MWh."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    format_version: int = 1
    label: str = ""
    timezone: str = "America/Los_Angeles"
    fitted_on: dict = Field(default_factory=dict, description="what the parameters were fitted on")
    profile: list[list[float]] = Field(description="[2][24] mean base price, [weekday|weekend][hour of day]")
    ar_lags: list[int] = Field(default_factory=lambda: [1, 2, 24])
    ar_coefs: list[float]
    innovation_std: list[float] = Field(description="[24] innovation scale by hour of day")
    innovation_df: Optional[float] = Field(None, description="Student-t degrees of freedom (None: Gaussian)")
    factor_loading: list[float] = Field(default_factory=lambda: [0.0] * 24,
                                        description="[24] loading of the daily factor by hour of day, $/MWh")
    factor_ar: float = Field(0.0, ge=-0.999, le=0.999, description="day-to-day AR(1) of the daily factor")
    spike_k: float = 5.0
    spike_threshold: float = Field(description="$/MWh above the hour's median that marks a spike in fitting")
    spike_start_prob: list[float] = Field(description="[24] probability a spike starts, by hour of day")
    spike_continue_prob: float = 0.0
    spike_log_mu: float = 4.0
    spike_log_sigma: float = 1.0
    spike_log_corr: float = Field(0.0, ge=-0.99, le=0.99,
                                  description="correlation of log jump sizes of consecutive spike hours")
    floor: float = -150.0
    cap: float = 1000.0

    @field_validator("profile")
    @classmethod
    def _profile_shape(cls, v):
        if len(v) != 2 or any(len(r) != 24 for r in v):
            raise ValueError("profile must be 2 x 24 (weekday/weekend x hour of day)")
        return v

    @field_validator("innovation_std", "spike_start_prob", "factor_loading")
    @classmethod
    def _len24(cls, v):
        if len(v) != 24:
            raise ValueError("needs 24 values (one per hour of day)")
        return v

    # ------------------------------------------------------------------ io
    def to_json(self, path: str | Path | None = None) -> str:
        """JSON text of the parameters; also written to ``path`` when given."""
        text = self.model_dump_json(indent=1)
        if path is not None:
            Path(path).write_text(text + "\n")
        return text

    @classmethod
    def from_json(cls, source: str | Path) -> "PriceModel":
        """From JSON text or a path to a JSON file."""
        if isinstance(source, Path) or (isinstance(source, str) and not source.lstrip().startswith("{")):
            p = Path(source)
            try:
                text = p.read_text()
            except OSError as exc:
                raise PriceDataError(f"{p}: cannot read price-model parameters: {exc}") from exc
        else:
            text = source
        try:
            return cls.model_validate(json.loads(text))
        except (ValueError, TypeError) as exc:
            raise PriceDataError(f"invalid price-model parameters ({str(source)[:80]}): {exc}") from exc

    # ------------------------------------------------------------------ fit
    @classmethod
    def fit(cls, series: pd.Series, *, label: str | None = None, spike_k: float = 5.0,
            ar_lags: tuple[int, ...] = (1, 2, 24), student_t: bool = True, daily_factor: bool = True,
            usable: np.ndarray | None = None,
            floor: float = -150.0, cap: float = 1000.0) -> "PriceModel":
        """Fit to an hourly series on continuous real hours (tz-aware index; >= 2 days).

        ``usable`` (bool per hour, default all): the hours the statistics are taken from. The
        others only keep the hours consecutive (e.g. held-out evaluation hours filled with
        anything): they enter no profile cell, no AR row (as target or lag), no daily-factor
        day and no spike count.
        """
        if not isinstance(series.index, pd.DatetimeIndex) or series.index.tz is None:
            raise PriceDataError("PriceModel.fit needs a series on a timezone-aware DatetimeIndex")
        x = series.to_numpy(dtype=np.float64)
        if len(x) < 48:
            raise PriceDataError(f"PriceModel.fit needs at least 48 hours, got {len(x)}")
        if not np.all(np.isfinite(x)):
            raise PriceDataError("PriceModel.fit: the series holds NaN or inf")
        steps = np.diff(series.index.as_unit("ns").asi8)
        if np.any(steps != 3_600_000_000_000):
            i = int(np.flatnonzero(steps != 3_600_000_000_000)[0])
            raise PriceDataError(f"PriceModel.fit: not consecutive real hours at {series.index[i]}")
        use = np.ones(len(x), dtype=bool) if usable is None else np.asarray(usable, dtype=bool).ravel()
        if use.shape != x.shape:
            raise PriceDataError(f"PriceModel.fit: usable has {use.size} values for {len(x)} hours")
        if use.sum() < 48:
            raise PriceDataError(f"PriceModel.fit needs at least 48 usable hours, got {int(use.sum())}")
        tz = str(series.index.tz)
        h, w = hour_features(series.index, tz)
        cell = w * 24 + h

        def cell_stat(v: np.ndarray, fn, mask: np.ndarray | None = None) -> np.ndarray:
            out = np.full(48, np.nan)
            m_all = use if mask is None else (mask & use)
            for c in range(48):
                sel = m_all & (cell == c)
                if sel.any():
                    out[c] = fn(v[sel])
            for c in range(48):  # empty cell: same hour of the other day type, then overall
                if np.isnan(out[c]):
                    other = out[(c + 24) % 48]
                    out[c] = other if np.isfinite(other) else fn(v[m_all])
            return out

        med = cell_stat(x, np.median)
        r = x - med[cell]
        ru = r[use]
        mad = 1.4826 * float(np.median(np.abs(ru - np.median(ru))))
        mad = max(mad, 1e-6)
        threshold = spike_k * mad
        spike = r > threshold
        spike &= use
        # base: spike hours interpolated from their usable neighbours
        b = pd.Series(np.where(spike | ~use, np.nan, x)).interpolate(limit_direction="both").to_numpy()
        jumps = (x - b)[spike]
        jumps = jumps[jumps > 0]
        prof = cell_stat(b, np.mean, ~spike)
        e = b - prof[cell]

        # daily factor: first principal component of the day x hour residual matrix
        loading = np.zeros(24)
        phi_f = 0.0
        day_code = _day_codes(series.index, tz)
        if daily_factor:
            ndays = int(day_code.max()) + 1
            D = np.zeros((ndays, 24))
            cnt = np.zeros((ndays, 24))
            np.add.at(D, (day_code[use], h[use]), e[use])
            np.add.at(cnt, (day_code[use], h[use]), 1.0)
            full_days = cnt.sum(axis=1) >= 23
            D = np.where(cnt > 0, D / np.maximum(cnt, 1), 0.0)
            if full_days.sum() >= 7:
                _, _, vt = np.linalg.svd(D[full_days], full_matrices=False)
                v = vt[0] * (1.0 if vt[0].sum() >= 0 else -1.0)
                f = D @ v
                sd = float(f[full_days].std())
                if sd > 0:
                    f = f / sd
                    loading = v * sd
                    fc = np.flatnonzero(full_days[1:] & full_days[:-1])
                    phi_f = float(np.clip(np.corrcoef(f[fc], f[fc + 1])[0, 1], -0.99, 0.99)) if len(fc) > 2 else 0.0
                    e = e - loading[h] * f[day_code]

        # AR on the residual, on rows where target and all lags are usable and no spike
        lags = sorted(int(k) for k in ar_lags)
        L = max(lags)
        ok = ~spike & use
        rows = np.arange(L, len(e))
        valid = ok[rows].copy()
        for k in lags:
            valid &= ok[rows - k]
        rows = rows[valid]
        if len(rows) < 4 * len(lags):
            raise PriceDataError(f"PriceModel.fit: too few clean hours ({len(rows)}) for AR lags {lags}")
        X = np.stack([e[rows - k] for k in lags], axis=1)
        y = e[rows]
        coefs, *_ = np.linalg.lstsq(X, y, rcond=None)
        coefs = _make_stationary(lags, coefs)
        u = y - X @ coefs
        hu = h[rows]
        glob = float(np.std(u))
        sig = np.empty(24)
        for hh in range(24):
            uh = u[hu == hh]
            n = len(uh)
            # shrink towards the global scale when an hour has few samples
            var = (np.sum(uh**2) + 10 * glob**2) / (n + 10)
            sig[hh] = np.sqrt(var)
        df = None
        if student_t:
            z = u / sig[hu]
            kurt = float(np.mean(z**4) / np.mean(z**2) ** 2 - 3.0)
            df = float(np.clip(4.0 + 6.0 / kurt, 4.5, 200.0)) if kurt > 0.03 else None

        # spikes: start probability by hour (shrunk), continuation, lognormal jumps; counted on
        # usable hours whose previous hour is usable too
        prev = np.concatenate([[False], spike[:-1]])
        use2 = use & np.concatenate([[False], use[:-1]])
        start = spike & ~prev & use2
        n_free = ~prev & use2
        p_all = start.sum() / max(n_free.sum(), 1)
        p_h = np.empty(24)
        for hh in range(24):
            sel = n_free & (h == hh)
            p_h[hh] = (start[sel].sum() + 24 * p_all) / (sel.sum() + 24)
        on_prev = spike[:-1] & use2[1:]
        cont = float(spike[1:][on_prev].mean()) if on_prev.any() else 0.0
        jall = x - b
        pair = spike[1:] & spike[:-1] & (jall[1:] > 0) & (jall[:-1] > 0)  # spike hours are usable
        rho_j = 0.0
        if pair.sum() >= 3:
            rho_j = float(np.clip(np.corrcoef(np.log(jall[1:][pair]), np.log(jall[:-1][pair]))[0, 1], -0.9, 0.9))
        if len(jumps) >= 2:
            lj = np.log(jumps)
            lmu, lsig = float(lj.mean()), float(max(lj.std(ddof=1), 1e-3))
        else:
            lmu, lsig = float(np.log(max(threshold, 1.0))), 0.5

        idx = series.index
        xu = x[use]
        return cls(
            label=label if label is not None else str(series.name or ""),
            timezone=tz,
            fitted_on={
                "start": str(idx[0]), "end": str(idx[-1]), "hours": int(use.sum()),
                "mean": float(xu.mean()), "std": float(xu.std()), "negative_share": float((xu < 0).mean()),
                "spike_hours": int(spike.sum()), "robust_std": mad,
            },
            profile=[prof[:24].round(6).tolist(), prof[24:].round(6).tolist()],
            ar_lags=lags,
            ar_coefs=[float(c) for c in coefs],
            innovation_std=sig.round(6).tolist(),
            innovation_df=df,
            factor_loading=loading.round(6).tolist(),
            factor_ar=phi_f,
            spike_log_corr=rho_j,
            spike_k=spike_k,
            spike_threshold=float(threshold),
            spike_start_prob=p_h.round(8).tolist(),
            spike_continue_prob=cont,
            spike_log_mu=lmu,
            spike_log_sigma=lsig,
            floor=floor,
            cap=cap,
        )

    # ------------------------------------------------------------------ pieces
    def _profile_at(self, index: pd.DatetimeIndex) -> np.ndarray:
        h, w = hour_features(index, self.timezone)
        return np.asarray(self.profile, dtype=np.float64)[w, h]

    @property
    def spike_mean(self) -> float:
        """Mean jump size of one spike hour, $/MWh (lognormal mean)."""
        return float(np.exp(self.spike_log_mu + 0.5 * self.spike_log_sigma**2))

    def spike_share(self) -> np.ndarray:
        """[24] long-run probability that an hour of each hour-of-day is a spike hour (approximate)."""
        p = np.asarray(self.spike_start_prob)
        q = self.spike_continue_prob
        return p / (1.0 - q + p)

    # ------------------------------------------------------------------ generate
    def generate(self, start: str | pd.Timestamp = "2017-01-01", days: int = 170, seed: int = 0,
                 tz: str | None = None, *, burn_in_h: int = 24 * 28) -> pd.Series:
        """Generate ``days`` local calendar days of hourly prices from local midnight of ``start``.

        Returns a float64 series on tz-aware continuous real hours (start of hour), in ``tz``
        (default: the model's zone); DST days have 23/25 hours. Same seed, same series.
        """
        tz = tz or self.timezone
        if days < 1:
            raise ValueError(f"days must be >= 1, got {days}")
        t0 = pd.Timestamp(start)
        t0 = (t0.tz_convert(tz) if t0.tz is not None else t0.tz_localize(tz)).normalize()
        end = (t0.tz_localize(None) + pd.Timedelta(days=days)).tz_localize(tz, nonexistent="shift_forward",
                                                                             ambiguous=False)
        index = pd.date_range(t0, end, freq="h", inclusive="left").as_unit("ns")
        n = len(index)
        rng = np.random.default_rng(seed)
        # residual AR with burn-in; hours of the burn-in follow on in real hours
        full = pd.date_range(t0 - burn_in_h * _HOUR, periods=burn_in_h + n, freq="h")
        hfull, _ = hour_features(full, self.timezone)
        sig = np.asarray(self.innovation_std)[hfull]
        if self.innovation_df is None:
            z = rng.standard_normal(len(full))
        else:
            nu = self.innovation_df
            z = rng.standard_t(nu, len(full)) * np.sqrt((nu - 2.0) / nu)
        a = np.zeros(max(self.ar_lags) + 1)
        a[0] = 1.0
        for k, c in zip(self.ar_lags, self.ar_coefs):
            a[k] = -c
        e = lfilter([1.0], a, sig * z)[burn_in_h:]
        # daily factor: AR(1) over local days, 60 days of burn-in
        dcode = _day_codes(index, tz)
        nd = int(dcode.max()) + 1
        phi = self.factor_ar
        fz = rng.standard_normal(nd + 60) * np.sqrt(1.0 - phi**2)
        fz[0] = rng.standard_normal()
        f = lfilter([1.0], [1.0, -phi], fz)[60:]
        hloc, _ = hour_features(index, self.timezone)
        e = e + np.asarray(self.factor_loading)[hloc] * f[dcode]
        # spikes: two-state chain, lognormal jumps
        h = hfull[burn_in_h:]
        u = rng.random(n)
        zj = rng.standard_normal(n)
        p_start = np.asarray(self.spike_start_prob)[h]
        q = self.spike_continue_prob
        rho = self.spike_log_corr
        on = np.zeros(n, dtype=bool)
        lz = np.zeros(n)
        state = False
        prev_z = 0.0
        for t in range(n):
            if state:
                state = u[t] < q
                cur = rho * prev_z + np.sqrt(1.0 - rho**2) * zj[t]
            else:
                state = u[t] < p_start[t]
                cur = zj[t]
            on[t] = state
            lz[t] = cur
            prev_z = cur
        jump = np.exp(self.spike_log_mu + self.spike_log_sigma * lz)
        x = self._profile_at(index) + e + np.where(on, jump, 0.0)
        x = np.clip(x, self.floor, self.cap)
        return pd.Series(x, index=pd.DatetimeIndex(index, name="time"), name=self.label or "model",
                         dtype=np.float64)

    # ------------------------------------------------------------------ forecast
    def conditional_mean(self, history_prices, history_index: pd.DatetimeIndex | None,
                         horizon_index: pd.DatetimeIndex) -> np.ndarray:
        """Expected price at each hour of ``horizon_index`` given only the past prices.

        ``history_prices`` are on consecutive real hours ``history_index`` (tz-aware;
        None: the hours just before ``horizon_index[0]``); every horizon hour must be
        after the last history hour. The forecast is the profile plus the AR
        recursion of the history residuals with zero future innovations, plus the
        expected spike contribution (long-run spike share of the hour times the
        mean jump). History hours above the spike threshold are treated as
        spikes: their residual is carried over from the previous hour, so a spike
        does not propagate through the AR part. Empty history: the unconditional mean.
        One origin of :meth:`rolling_conditional_mean`, which does the filtering.
        """
        horizon_index = pd.DatetimeIndex(horizon_index)
        if horizon_index.tz is None:
            raise ValueError("horizon_index must be timezone-aware")
        hist = np.asarray(history_prices, dtype=np.float64).ravel()
        if history_index is None:
            history_index = pd.date_range(end=horizon_index[0] - _HOUR, periods=len(hist), freq="h")
        history_index = pd.DatetimeIndex(history_index)
        if len(history_index) != len(hist):
            raise ValueError(f"history_prices ({len(hist)}) and history_index ({len(history_index)}) differ in length")
        if not np.all(np.isfinite(hist)):
            raise ValueError("history_prices holds NaN or inf")
        if len(horizon_index) == 0:
            return np.empty(0)
        if len(hist) == 0:
            hz, _ = hour_features(horizon_index, self.timezone)
            return self._profile_at(horizon_index) + self.spike_share()[hz] * self.spike_mean
        hns = history_index.as_unit("ns").asi8
        if len(hns) > 1 and np.any(np.diff(hns) != 3_600_000_000_000):
            raise ValueError("history_index must be consecutive real hours")
        ahead = np.asarray((horizon_index - history_index[-1]) / _HOUR)
        if np.any(ahead < 1) or np.any(ahead != np.round(ahead)):
            raise ValueError("every horizon hour must be a whole number of hours after the last history hour")
        ahead = ahead.astype(np.int64)
        K = int(ahead.max())
        hours = pd.date_range(history_index[0], periods=len(hist) + K, freq="h")  # consecutive real hours
        return self.rolling_conditional_mean(hist, hours, len(hist) - 1, 1, K)[0, ahead - 1]

    def rolling_conditional_mean(self, prices, index: pd.DatetimeIndex, first: int, steps: int,
                                 horizon: int) -> np.ndarray:
        """:meth:`conditional_mean` for ``steps`` consecutive forecast origins at once, shape (steps, horizon).

        Row j is ``conditional_mean(prices[:first + j + 1], index[:first + j + 1],
        index[first + j + 1 : first + j + 1 + horizon])``: the next ``horizon`` hours given the
        prices up to hour ``first + j`` only (the same numbers, to float rounding; tested). The
        index work (hours, day codes, profile) is done once for all origins, so a session's
        forecasts cost about one :meth:`conditional_mean` call. ``prices`` needs the hours up to
        ``first + steps - 1``; ``index`` (tz-aware consecutive hours) up to
        ``first + steps - 1 + horizon``.
        """
        first, steps, horizon = int(first), int(steps), int(horizon)
        if first < 0 or steps < 1 or horizon < 1:
            raise ValueError(f"need first >= 0, steps >= 1, horizon >= 1; got {first}, {steps}, {horizon}")
        index = pd.DatetimeIndex(index)
        if index.tz is None:
            raise ValueError("index must be timezone-aware")
        n_hist = first + steps
        if len(index) < n_hist + horizon:
            raise ValueError(f"index has {len(index)} hours; {n_hist + horizon} needed")
        x = np.asarray(prices, dtype=np.float64).ravel()[:n_hist]
        if x.size < n_hist:
            raise ValueError(f"prices has {x.size} hours; {n_hist} needed")
        if not np.all(np.isfinite(x)):
            raise ValueError("prices holds NaN or inf")
        idx = index[: n_hist + horizon]
        if np.any(np.diff(idx.as_unit("ns").asi8) != 3_600_000_000_000):
            raise ValueError("index must be consecutive real hours")
        hh, _ = hour_features(idx, self.timezone)
        prof = self._profile_at(idx)
        base = prof + self.spike_share()[hh] * self.spike_mean
        codes = _day_codes(idx, self.timezone)
        lam = np.asarray(self.factor_loading)
        phi = self.factor_ar
        s2 = self._ar_marginal_var_cached
        # residuals of the history; spike hours carry the previous residual (a causal fill)
        r = x - prof[:n_hist]
        spike = r > self.spike_threshold
        if spike.any():
            r = pd.Series(np.where(spike, np.nan, r)).ffill().fillna(0.0).to_numpy()
        lh = lam[hh[:n_hist]]
        dh = codes[:n_hist]
        # the daily factor of every day, filtered on all of its hours (used for days before an origin's day)
        days = np.unique(dh)
        f_full, P_full = {}, {}
        f_hat, P = 0.0, 1.0
        for d in days:
            m0, P0 = (0.0, 1.0) if d == dh[0] else (phi * f_hat, phi**2 * P + (1.0 - phi**2))
            sel = dh == d
            P = 1.0 / (1.0 / P0 + np.sum(lh[sel] ** 2) / s2)
            f_hat = P * (m0 / P0 + np.sum(lh[sel] * r[sel]) / s2)
            f_full[d], P_full[d] = f_hat, P
        L = max(self.ar_lags)
        out = np.empty((steps, horizon))
        buf = np.zeros((steps, L + horizon))
        f_now = np.empty(steps)
        for j in range(steps):
            t = first + j
            d = dh[t]
            m0, P0 = (0.0, 1.0) if d == dh[0] else (phi * f_full[d - 1], phi**2 * P_full[d - 1] + (1.0 - phi**2))
            start = int(np.searchsorted(dh, d))  # first hour of the origin's day
            sl = slice(start, t + 1)
            P_t = 1.0 / (1.0 / P0 + np.sum(lh[sl] ** 2) / s2)
            f_t = P_t * (m0 / P0 + np.sum(lh[sl] * r[sl]) / s2)
            f_now[j] = f_t
            lo = max(0, t + 1 - L)
            f_day = np.array([f_t if dh[i] == d else f_full[dh[i]] for i in range(lo, t + 1)])
            eps = r[lo : t + 1] - lh[lo : t + 1] * f_day
            buf[j, L - eps.size : L] = eps
        for jj in range(horizon):  # AR recursion with zero future innovations, all origins at once
            c = L + jj
            buf[:, c] = sum(coef * buf[:, c - k] for k, coef in zip(self.ar_lags, self.ar_coefs))
        for j in range(steps):
            t = first + j
            fut = slice(t + 1, t + 1 + horizon)
            f_fut = f_now[j] * phi ** (codes[fut] - dh[t]).astype(np.float64)
            out[j] = base[fut] + lam[hh[fut]] * f_fut + buf[j, L:]
        return out

    def sample_paths(self, history_prices, history_index: pd.DatetimeIndex | None,
                     horizon_index: pd.DatetimeIndex, num_paths: int,
                     rng: np.random.Generator, centre=None) -> np.ndarray:
        """``num_paths`` price paths of ``horizon_index`` given the past prices, shape (num_paths, H).

        Each path is :meth:`conditional_mean` plus the model's own deviations from it: the
        hourly AR residual driven by fresh innovations (Student-t where the model has one),
        a daily-factor deviation (AR(1) across local days from N(0, 1)) and the spike chain
        (started off) with lognormal jumps, less the expected spike contribution the mean
        already holds, clipped to [floor, cap]. The deviations ignore the history beyond
        what the conditional mean uses, so the paths scatter around that mean. For
        scenario-based (stochastic) MPC. ``centre`` (H,) replaces the conditional mean as the
        centre of the paths (e.g. a blended forecast); the deviations stay the same.
        """
        if centre is None:
            mean = self.conditional_mean(history_prices, history_index, horizon_index)
        else:
            mean = np.asarray(centre, dtype=np.float64)
        horizon_index = pd.DatetimeIndex(horizon_index)
        S, H = int(num_paths), len(horizon_index)
        if mean.shape != (H,):
            raise ValueError(f"centre must have shape ({H},), got {mean.shape}")
        if S < 1:
            raise ValueError(f"num_paths must be >= 1, got {num_paths}")
        hz, _ = hour_features(horizon_index, self.timezone)
        sig = np.asarray(self.innovation_std)[hz]
        if self.innovation_df is None:
            z = rng.standard_normal((S, H))
        else:
            nu = self.innovation_df
            z = rng.standard_t(nu, (S, H)) * np.sqrt((nu - 2.0) / nu)
        a = np.zeros(max(self.ar_lags) + 1)
        a[0] = 1.0
        for k, c in zip(self.ar_lags, self.ar_coefs):
            a[k] = -c
        dev = lfilter([1.0], a, sig * z, axis=1)
        codes = _day_codes(horizon_index, self.timezone)
        nd = int(codes.max()) + 1
        phi = self.factor_ar
        fz = rng.standard_normal((S, nd))
        f = np.empty((S, nd))
        f[:, 0] = fz[:, 0] * np.sqrt(1.0 - phi**2)
        for d in range(1, nd):
            f[:, d] = phi * f[:, d - 1] + np.sqrt(1.0 - phi**2) * fz[:, d]
        dev = dev + np.asarray(self.factor_loading)[hz] * f[:, codes]
        u = rng.random((S, H))
        lz = rng.standard_normal((S, H))
        p_start = np.asarray(self.spike_start_prob)[hz]
        q, rho = self.spike_continue_prob, self.spike_log_corr
        on = np.zeros((S, H), dtype=bool)
        state = np.zeros(S, dtype=bool)
        prev = np.zeros(S)
        for t in range(H):
            cur = np.where(state, rho * prev + np.sqrt(1.0 - rho**2) * lz[:, t], lz[:, t])
            state = np.where(state, u[:, t] < q, u[:, t] < p_start[t])
            on[:, t] = state
            lz[:, t] = cur
            prev = cur
        jump = np.where(on, np.exp(self.spike_log_mu + self.spike_log_sigma * lz), 0.0)
        dev = dev + jump - self.spike_share()[hz] * self.spike_mean
        return np.clip(mean + dev, self.floor, self.cap)

    @functools.cached_property
    def _ar_marginal_var_cached(self) -> float:
        """:meth:`_ar_marginal_var`, computed once per (frozen) model: every forecast of every session needs it."""
        return self._ar_marginal_var()

    def _ar_marginal_var(self) -> float:
        """Marginal variance of the hourly AR residual (mean innovation variance x impulse energy)."""
        a = np.zeros(max(self.ar_lags) + 1)
        a[0] = 1.0
        for k, c in zip(self.ar_lags, self.ar_coefs):
            a[k] = -c
        imp = np.zeros(24 * 60)
        imp[0] = 1.0
        g = lfilter([1.0], a, imp)
        return float(np.mean(np.square(self.innovation_std)) * np.sum(g**2))


def _day_codes(index: pd.DatetimeIndex, tz: str) -> np.ndarray:
    """0-based local calendar day number of each hour (relative to the first hour's day)."""
    idx = index.tz_convert(tz)
    d = np.asarray(idx.tz_localize(None).normalize().as_unit("ns").asi8 // 86_400_000_000_000)
    return (d - d[0]).astype(np.int64)


def _make_stationary(lags: list[int], coefs: np.ndarray) -> np.ndarray:
    """Shrink AR coefficients until the companion matrix has spectral radius < 0.999."""
    L = max(lags)
    c = np.asarray(coefs, dtype=np.float64).copy()
    for _ in range(60):
        comp = np.zeros((L, L))
        for k, a in zip(lags, c):
            comp[0, k - 1] = a
        comp[1:, :-1] = np.eye(L - 1) if L > 1 else comp[1:, :-1]
        if np.max(np.abs(np.linalg.eigvals(comp))) < 0.999:
            return c
        c *= 0.98
    return c


def fit(series: pd.Series, **kw) -> PriceModel:
    """:meth:`PriceModel.fit`."""
    return PriceModel.fit(series, **kw)


def default_price_model() -> PriceModel:
    """The shipped model, fitted on CAISO 2017 DLAP_PGAE-APND (Jan 1 .. Jun 19, all hours)."""
    text = resources.files("fedcharge").joinpath("data", DEFAULT_PARAMS_RESOURCE).read_text()
    return PriceModel.from_json(text)


def price_stats(series: pd.Series) -> dict:
    """Summary statistics used to hold a model against data (all in $/MWh except shares/correlations).

    ``profile``: mean by local hour of day (24 values); ``median_profile`` likewise.
    """
    x = series.to_numpy(dtype=np.float64)
    h = np.asarray(series.index.hour)
    s = pd.Series(x)
    prof = pd.Series(x).groupby(h).mean().reindex(range(24)).to_numpy()
    mprof = pd.Series(x).groupby(h).median().reindex(range(24)).to_numpy()
    return {
        "hours": int(len(x)),
        "mean": float(x.mean()),
        "std": float(x.std()),
        "median": float(np.median(x)),
        "p99": float(np.percentile(x, 99)),
        "max": float(x.max()),
        "min": float(x.min()),
        "negative_share": float((x < 0).mean()),
        "lag1_autocorr": float(s.autocorr(1)),
        "lag24_autocorr": float(s.autocorr(24)),
        "profile": prof,
        "median_profile": mprof,
    }
