"""The offline price model: fit, generation held against the real 2017 file, JSON, DST, forecast."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from fedcharge.prices import PriceDataError, PriceModel, default_price_model, load_caiso_series, price_stats

TZ = "America/Los_Angeles"
PGAE = "DLAP_PGAE-APND"
CLIP = 150.0  # $/MWh: statistics of the clipped series are not dominated by a handful of spikes

# Tolerances, model (365 generated days from 2017-01-01) minus real (DLAP_PGAE 2017, 4,079 h).
# Derived from seeds 0..199 of the shipped model (range of the difference over those seeds in
# brackets) with a small margin: 197 of the 200 seeds pass every check (138, 150, 164 miss one or
# two); the test runs seeds 0, 1, 2, 2017. Each autocorrelation check fails for an iid series with
# the real marginal (tests below). The raw std and raw profile are loose because a few spikes of
# up to $905/MWh dominate them in the real file too; the clipped (at 150 $/MWh) versions are tight.
TOL = {
    "mean": 4.0,            # [-3.3, +2.6] $/MWh (real 25.20)
    "std": 14.0,            # [-10.9, +4.5] $/MWh (real 39.75)
    "std_clip": 2.0,        # [-1.3, +1.5] $/MWh (real 21.57)
    "negative_share": 0.05,  # [-0.053, +0.020] (real 0.105; the model is biased low by ~0.013)
    "lag1": 0.25,           # [-0.23, +0.05] (real 0.426; the model is biased low by ~0.11)
    "lag1_clip": 0.15,      # [-0.15, +0.01] (real 0.635)
    "lag24": 0.12,          # [-0.088, +0.045] (real 0.160)
    "lag24_clip": 0.13,     # [-0.137, +0.033] (real 0.380)
    "profile_clip_max": 7.5,  # max over the 24 hours of |hourly mean diff|, clipped series [1.7, 9.0]
    "profile_rms": 5.5,     # RMS over the 24 hours of the raw hourly-mean diff [2.0, 5.1]
    "median_profile_max": 11.0,  # max |hourly median diff| [2.2, 9.7]
}


def compare(gen: pd.Series, real: pd.Series) -> dict[str, float]:
    """Differences gen - real of every statistic the tolerances above bound."""
    g, r = price_stats(gen), price_stats(real)
    gc, rc = price_stats(gen.clip(upper=CLIP)), price_stats(real.clip(upper=CLIP))
    return {
        "mean": g["mean"] - r["mean"],
        "std": g["std"] - r["std"],
        "std_clip": gc["std"] - rc["std"],
        "negative_share": g["negative_share"] - r["negative_share"],
        "lag1": g["lag1_autocorr"] - r["lag1_autocorr"],
        "lag1_clip": gc["lag1_autocorr"] - rc["lag1_autocorr"],
        "lag24": g["lag24_autocorr"] - r["lag24_autocorr"],
        "lag24_clip": gc["lag24_autocorr"] - rc["lag24_autocorr"],
        "profile_clip_max": float(np.max(np.abs(gc["profile"] - rc["profile"]))),
        "profile_rms": float(np.sqrt(np.mean((g["profile"] - r["profile"]) ** 2))),
        "median_profile_max": float(np.max(np.abs(g["median_profile"] - r["median_profile"]))),
    }


def failures(diff: dict[str, float]) -> list[str]:
    return [k for k, v in diff.items() if abs(v) > TOL[k]]


@pytest.fixture(scope="module")
def pgae(caiso_xlsx) -> pd.Series:
    return load_caiso_series(caiso_xlsx, PGAE)


@pytest.fixture(scope="module")
def model() -> PriceModel:
    return default_price_model()


# ----------------------------------------------------------------------------- held against the real file
@pytest.mark.parametrize("seed", [0, 1, 2, 2017])
def test_generated_year_matches_real_statistics(model, pgae, seed):
    gen = model.generate("2017-01-01", 365, seed)
    diff = compare(gen, pgae)
    assert failures(diff) == [], {k: round(v, 3) for k, v in diff.items()}


def test_shuffled_real_series_fails_the_autocorrelation_checks(pgae):
    """Same marginal (mean, std, negative share, spikes) but no time structure: the checks must fail."""
    rng = np.random.default_rng(0)
    shuffled = pd.Series(rng.permutation(pgae.to_numpy()), index=pgae.index)
    diff = compare(shuffled, pgae)
    bad = failures(diff)
    assert {"lag1", "lag1_clip", "lag24", "lag24_clip"} <= set(bad), diff
    assert "negative_share" not in bad and "mean" not in bad  # the marginal checks alone cannot tell


def test_iid_around_the_profile_fails_lag1(model, pgae):
    """Profile + iid noise of the right overall std: hourly shape is right, persistence is not."""
    gen = model.generate("2017-01-01", 365, 0)
    base = np.asarray(model.profile)[(gen.index.day_of_week >= 5).astype(int), gen.index.hour]
    rng = np.random.default_rng(1)
    iid = pd.Series(base + rng.standard_normal(len(gen)) * np.std(gen.to_numpy() - base), index=gen.index)
    bad = failures(compare(iid, pgae))
    assert "lag1" in bad and "lag1_clip" in bad


def test_shipped_parameters_are_the_fit_of_the_real_file(model, pgae):
    refit = PriceModel.fit(pgae, label=PGAE)
    assert refit.ar_lags == model.ar_lags == [1, 2, 24]
    np.testing.assert_allclose(refit.ar_coefs, model.ar_coefs, atol=1e-9)
    np.testing.assert_allclose(refit.profile, model.profile, atol=1e-5)
    np.testing.assert_allclose(refit.factor_loading, model.factor_loading, atol=1e-5)
    assert refit.spike_threshold == pytest.approx(model.spike_threshold)
    assert model.fitted_on["hours"] == 4079
    assert model.fitted_on["spike_hours"] == 73
    assert model.label == PGAE and model.timezone == TZ
    # numbers a reader can check against data/README.md
    assert model.fitted_on["mean"] == pytest.approx(25.20, abs=0.01)
    assert model.fitted_on["negative_share"] == pytest.approx(0.105, abs=0.001)
    # the model's long-run mean (profile + expected spikes, 5 weekdays : 2 weekend days) vs the real 25.20
    prof = (5 * np.asarray(model.profile[0]) + 2 * np.asarray(model.profile[1])) / 7
    long_run = np.mean(prof + model.spike_share() * model.spike_mean)
    assert long_run == pytest.approx(25.20, abs=1.5)


# ----------------------------------------------------------------------------- generation mechanics
def test_generate_is_continuous_real_hours_with_dst(model):
    s = model.generate("2017-03-01", 280, 5)
    assert str(s.index.tz) == TZ and s.dtype == np.float64 and not s.isna().any()
    assert np.all(np.diff(s.index.as_unit("ns").asi8) == 3_600_000_000_000)
    assert s.index[0] == pd.Timestamp("2017-03-01 00:00", tz=TZ)
    assert s.index[-1] == pd.Timestamp("2017-12-05 23:00", tz=TZ)
    assert len(s["2017-03-12"]) == 23 and len(s["2017-11-05"]) == 25
    assert len(s) == 280 * 24
    assert s.min() >= model.floor and s.max() <= model.cap
    pd.testing.assert_series_equal(s, model.generate("2017-03-01", 280, 5))
    assert not np.allclose(s.to_numpy(), model.generate("2017-03-01", 280, 6).to_numpy())
    utc = model.generate("2017-01-01", 3, 0, tz="UTC")
    assert len(utc) == 72 and str(utc.index.tz) == "UTC"


def test_json_round_trip_and_bad_params(model, tmp_path):
    p = tmp_path / "m.json"
    model.to_json(p)
    again = PriceModel.from_json(p)
    assert again == model
    assert PriceModel.from_json(model.to_json()) == model
    pd.testing.assert_series_equal(again.generate("2017-01-01", 10, 3), model.generate("2017-01-01", 10, 3))
    p.write_text('{"profile": [[1, 2]]}')
    with pytest.raises(PriceDataError, match="invalid price-model parameters"):
        PriceModel.from_json(p)
    with pytest.raises(PriceDataError, match="cannot read"):
        PriceModel.from_json(tmp_path / "absent.json")


def test_fit_recovers_its_own_parameters(model):
    gen = model.generate("2018-01-01", 730, 11)
    m2 = PriceModel.fit(gen)
    assert np.max(np.abs(np.asarray(m2.profile) - np.asarray(model.profile))) < 6.0
    assert m2.ar_coefs[0] == pytest.approx(model.ar_coefs[0], abs=0.1)
    assert m2.factor_ar == pytest.approx(model.factor_ar, abs=0.15)
    assert m2.spike_continue_prob == pytest.approx(model.spike_continue_prob, abs=0.12)
    assert np.mean(m2.spike_start_prob) == pytest.approx(np.mean(model.spike_start_prob), rel=0.5)


def test_fit_takes_nothing_from_unusable_hours(model):
    """Hours marked not ``usable`` only keep the series consecutive: whatever they hold, the fit
    is the same, and it matches the law of the usable hours. Treating median filler as data
    instead (what fitting the training hours did before ``usable``) dilutes the residual
    scale: a spike threshold and innovation scale far too small."""
    gen = model.generate("2017-01-01", 150, seed=3)
    use = np.asarray(gen.index.day <= 20)
    rng = np.random.default_rng(0)
    filler = gen.to_numpy().copy()
    cell = (gen.index.day_of_week >= 5).astype(int) * 24 + gen.index.hour
    med = pd.Series(filler[use]).groupby(np.asarray(cell)[use]).median()
    filler[~use] = med.loc[np.asarray(cell)[~use]].to_numpy()
    garbage = gen.to_numpy().copy()
    garbage[~use] = rng.uniform(-150.0, 1000.0, int((~use).sum()))
    a = PriceModel.fit(pd.Series(filler, index=gen.index), usable=use)
    b = PriceModel.fit(pd.Series(garbage, index=gen.index), usable=use)
    assert a == b
    assert a.fitted_on["hours"] == int(use.sum())
    whole = PriceModel.fit(gen)  # the same law on every hour
    assert a.spike_threshold == pytest.approx(whole.spike_threshold, rel=0.1)
    assert np.mean(a.innovation_std) == pytest.approx(np.mean(whole.innovation_std), rel=0.1)
    assert a.ar_coefs[0] == pytest.approx(whole.ar_coefs[0], abs=0.1)
    assert np.mean(a.spike_start_prob) == pytest.approx(np.mean(whole.spike_start_prob), rel=0.35)
    naive = PriceModel.fit(pd.Series(filler, index=gen.index))
    assert naive.spike_threshold < 0.8 * whole.spike_threshold
    with pytest.raises(PriceDataError, match="usable has 10 values"):
        PriceModel.fit(gen, usable=np.ones(10, bool))
    with pytest.raises(PriceDataError, match="at least 48 usable hours"):
        PriceModel.fit(gen, usable=np.arange(len(gen)) < 30)


def test_training_model_sees_no_evaluation_price(model):
    """``fit_training_model`` takes every statistic from the training hours: evaluation prices
    replaced by anything give the same model, whose scales are those of the whole series."""
    from fedcharge.prices import PriceData
    from helpers import fit_training_model

    gen = model.generate("2017-01-01", 120, seed=8)
    data = PriceData(gen, region="gen")
    other = gen.copy()
    other[~data.is_train] = np.random.default_rng(1).uniform(-150.0, 1000.0, int((~data.is_train).sum()))
    fitted = fit_training_model(data)
    assert fitted == fit_training_model(PriceData(other, region="gen"))
    assert fitted.fitted_on["hours"] == int(data.is_train.sum())
    # and the residual scale is that of the prices, not diluted by the filler of the evaluation hours
    assert fitted.spike_threshold == pytest.approx(PriceModel.fit(gen).spike_threshold, rel=0.15)


def test_fit_rejects_bad_series():
    idx = pd.date_range("2017-01-01", periods=30, freq="h", tz=TZ)
    with pytest.raises(PriceDataError, match="at least 48 hours"):
        PriceModel.fit(pd.Series(np.ones(30), index=idx))
    idx = pd.date_range("2017-01-01", periods=60, freq="h", tz=TZ)
    x = np.arange(60.0)
    x[7] = np.nan
    with pytest.raises(PriceDataError, match="NaN"):
        PriceModel.fit(pd.Series(x, index=idx))
    with pytest.raises(PriceDataError, match="consecutive real hours"):
        PriceModel.fit(pd.Series(np.arange(59.0), index=idx.delete(10)))


# ----------------------------------------------------------------------------- forecast
def test_conditional_mean_structure(model):
    hz = pd.date_range("2017-05-02 00:00", periods=48, freq="h", tz=TZ)
    uncond = model.conditional_mean([], None, hz)
    prof = np.asarray(model.profile)[0, hz.hour]
    expected = prof + model.spike_share()[hz.hour] * model.spike_mean
    np.testing.assert_allclose(uncond, expected)
    hist_idx = pd.date_range(end=hz[0] - pd.Timedelta(hours=1), periods=48, freq="h")
    hist_base = np.asarray(model.profile)[(hist_idx.day_of_week >= 5).astype(int), hist_idx.hour]
    high = model.conditional_mean(hist_base + 30.0, hist_idx, hz)
    dev = high - uncond
    assert dev[0] > 15.0  # a high recent residual persists
    assert dev[0] > dev[5] > 0 and abs(dev[-1]) < dev[0] / 2  # and decays
    # a spike in the last history hour does not propagate through the AR part
    spiky = hist_base.copy()
    spiky[-1] += 800.0
    np.testing.assert_allclose(model.conditional_mean(spiky, hist_idx, hz),
                               model.conditional_mean(hist_base, hist_idx, hz))
    # horizon not after the history
    with pytest.raises(ValueError, match="after the last history hour"):
        model.conditional_mean(hist_base, hist_idx, hist_idx[-3:])


def reference_conditional_mean(model, hist, history_index, horizon_index):
    """An independent per-origin implementation of the conditional mean: the daily factor
    filtered day by day (Gaussian prior from the previous day's AR(1)), then the AR recursion of
    the remaining residual. The oracle ``rolling_conditional_mean`` (and so ``conditional_mean``,
    one origin of it) is held to."""
    from fedcharge.prices.model import _HOUR, _day_codes, hour_features

    hist = np.asarray(hist, dtype=np.float64)
    ahead = np.asarray((horizon_index - history_index[-1]) / _HOUR).astype(np.int64)
    base = (model._profile_at(horizon_index)
            + model.spike_share()[hour_features(horizon_index, TZ)[0]] * model.spike_mean)
    r = hist - model._profile_at(history_index)
    r = pd.Series(np.where(r > model.spike_threshold, np.nan, r)).ffill().fillna(0.0).to_numpy()
    lam, phi, s2 = np.asarray(model.factor_loading), model.factor_ar, model._ar_marginal_var()
    hh, _ = hour_features(history_index, TZ)
    codes = _day_codes(history_index.append(horizon_index), TZ)
    dh, dz = codes[: len(hist)], codes[len(hist):]
    f_hat, P = 0.0, 1.0
    f_day = np.zeros(len(hist))
    for d in np.unique(dh):
        sel = dh == d
        m0, P0 = (0.0, 1.0) if d == dh[0] else (phi * f_hat, phi**2 * P + (1.0 - phi**2))
        P = 1.0 / (1.0 / P0 + np.sum(lam[hh[sel]] ** 2) / s2)
        f_hat = P * (m0 / P0 + np.sum(lam[hh[sel]] * r[sel]) / s2)
        f_day[sel] = f_hat
    eps = r - lam[hh] * f_day
    L, K = max(model.ar_lags), int(ahead.max())
    buf = np.zeros(L + K)
    m = min(L, len(eps))
    buf[L - m:L] = eps[len(eps) - m:]
    for j in range(K):
        buf[L + j] = sum(c * buf[L + j - k] for k, c in zip(model.ar_lags, model.ar_coefs))
    f_fut = f_hat * phi ** (dz - dh[-1]).astype(np.float64)
    return base + lam[hour_features(horizon_index, TZ)[0]] * f_fut + buf[L - 1 + ahead]


@pytest.mark.parametrize("first, steps, horizon", [(0, 4, 3), (23, 14, 12), (40, 30, 24)])
def test_rolling_conditional_mean_is_conditional_mean_per_origin(model, first, steps, horizon):
    """Row j equals the reference conditional mean given the prices up to hour first + j, also
    across the DST spring-forward day (2017-03-12 has 23 hours) and with spike hours in the
    history; ``conditional_mean`` agrees, also for a horizon that starts hours later."""
    series = model.generate("2017-03-09", 6, seed=5)
    x = series.to_numpy().copy()
    x[[30, 31, 55]] += [700.0, 400.0, 900.0]  # spikes: carried, not propagated
    idx = series.index
    rolled = model.rolling_conditional_mean(x, idx, first, steps, horizon)
    assert rolled.shape == (steps, horizon)
    for j in range(steps):
        t = first + j
        expected = reference_conditional_mean(model, x[: t + 1], idx[: t + 1], idx[t + 1 : t + 1 + horizon])
        np.testing.assert_allclose(rolled[j], expected, rtol=0, atol=1e-9)
        np.testing.assert_allclose(model.conditional_mean(x[: t + 1], idx[: t + 1], idx[t + 1 : t + 1 + horizon]),
                                   expected, rtol=0, atol=1e-9)
        later = idx[t + 3 : t + 3 + horizon]  # a horizon that starts 3 hours after the last price
        np.testing.assert_allclose(model.conditional_mean(x[: t + 1], idx[: t + 1], later),
                                   reference_conditional_mean(model, x[: t + 1], idx[: t + 1], later),
                                   rtol=0, atol=1e-9)
    # causal: prices after the last origin change nothing
    y = x.copy()
    y[first + steps :] += 1e3
    np.testing.assert_array_equal(model.rolling_conditional_mean(y, idx, first, steps, horizon), rolled)


def test_rolling_conditional_mean_rejects_bad_input(model):
    idx = pd.date_range("2017-05-01", periods=40, freq="h", tz=TZ)
    x = np.full(40, 30.0)
    with pytest.raises(ValueError, match="index has 40 hours; 42 needed"):
        model.rolling_conditional_mean(x, idx, 30, 10, 2)
    with pytest.raises(ValueError, match="NaN"):
        model.rolling_conditional_mean(np.where(np.arange(40) == 3, np.nan, x), idx, 10, 5, 3)
    with pytest.raises(ValueError, match="timezone-aware"):
        model.rolling_conditional_mean(x, idx.tz_localize(None), 10, 5, 3)
    with pytest.raises(ValueError, match="consecutive"):
        model.rolling_conditional_mean(x, idx.delete(5), 10, 5, 3)
    with pytest.raises(ValueError, match="horizon >= 1"):
        model.rolling_conditional_mean(x, idx, 10, 5, 0)


def test_conditional_mean_beats_the_profile_on_real_prices(model, pgae):
    x, idx = pgae.to_numpy(), pgae.index
    y_clip = np.minimum(x, 200.0)  # score on clipped prices: unforecastable spikes would dominate
    day_cm, day_prof, h1_cm, h1_prof = [], [], [], []
    for t0 in range(24 * 14, len(x) - 24, 24):  # every midnight: the next 24 hours from the past 7 days
        hz = idx[t0:t0 + 24]
        day_cm.append(np.abs(model.conditional_mean(x[t0 - 168:t0], idx[t0 - 168:t0], hz) - y_clip[t0:t0 + 24]).mean())
        day_prof.append(np.abs(model.conditional_mean([], None, hz) - y_clip[t0:t0 + 24]).mean())
        one = idx[t0 + 11:t0 + 12]
        h1_cm.append(abs(model.conditional_mean(x[t0 - 37:t0 + 11], idx[t0 - 37:t0 + 11], one)[0] - y_clip[t0 + 11]))
        h1_prof.append(abs(model.conditional_mean([], None, one)[0] - y_clip[t0 + 11]))
    assert np.mean(day_cm) < np.mean(day_prof) - 0.5   # measured 11.3 vs 12.4 $/MWh
    assert np.mean(h1_cm) < 0.85 * np.mean(h1_prof)


def test_lfilter_is_scipys_all_pole_filter_bit_for_bit():
    """The price model's AR recursion gives scipy.signal.lfilter's result to the last bit, for
    the fitted model's lags (1, 2, 24), the daily AR(1) and a batch of paths along axis 1."""
    from scipy.signal import lfilter as scipy_lfilter

    from fedcharge.prices.model import lfilter

    model = default_price_model()
    a = np.zeros(max(model.ar_lags) + 1)
    a[0] = 1.0
    for k, c in zip(model.ar_lags, model.ar_coefs):
        a[k] = -c
    rng = np.random.default_rng(5)
    x = rng.standard_normal(3000) * 12.0
    paths = rng.standard_normal((64, 40)) * 7.0
    daily = [1.0, -model.factor_ar]
    assert np.array_equal(lfilter([1.0], a, x), scipy_lfilter([1.0], a, x))
    assert np.array_equal(lfilter([1.0], a, paths, axis=1), scipy_lfilter([1.0], a, paths, axis=1))
    assert np.array_equal(lfilter([1.0], daily, x), scipy_lfilter([1.0], daily, x))
    assert not np.array_equal(lfilter([1.0], a, x), x)  # the recursion did something
    with pytest.raises(ValueError, match="a\\[0\\] = 1"):
        lfilter([1.0], [2.0, 0.5], x)
