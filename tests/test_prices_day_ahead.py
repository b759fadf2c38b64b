"""Day-ahead inputs: the two readers on the real files (DST-correct alignment onto the CAISO price
series' local hours), their errors, and what is known when."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from fedcharge.prices import PriceDataError, load_caiso_series
from fedcharge.prices.day_ahead import align, known_from, read_day_ahead_price_proxy, read_demand_forecast

TZ = "America/Los_Angeles"
PGAE = "DLAP_PGAE-APND"


def local(s: str) -> pd.Timestamp:
    return pd.Timestamp(s, tz=TZ)


@pytest.fixture(scope="module")
def real_prices(caiso_xlsx) -> pd.Series:
    return load_caiso_series(caiso_xlsx, PGAE)


def test_demand_forecast_lands_on_the_price_series_hours_dst_day_included(demand_forecast_csv, real_prices):
    """Every one of the 4,079 price hours (2017-01-01 .. 2017-06-19, the 23-hour DST day included)
    gets the file's value of the UTC hour it is: hour-ending 09:00 UTC is 00:00 PST, hour-ending
    11:00 UTC on 2017-03-12 is 03:00 PDT (02:00 does not exist); the forecast misses the cleaned
    demand by 1.9 % there (the data README's figure)."""
    dem = read_demand_forecast(demand_forecast_csv)
    raw = pd.read_csv(demand_forecast_csv, dtype=str).set_index("date_time")
    idx = real_prices.index
    fc = align(dem["forecast_mw"], idx, source=str(demand_forecast_csv), what="day-ahead demand forecast")
    demand = align(dem["demand_mw"], idx, source=str(demand_forecast_csv), what="demand")
    assert fc.shape == (4079,) and np.all(np.isfinite(fc))
    pos = {t: i for i, t in enumerate(idx)}
    for hour, utc_ending in (("2017-01-01 00:00", "2017-01-01 09:00:00"), ("2017-03-12 01:00", "2017-03-12 10:00:00"),
                             ("2017-03-12 03:00", "2017-03-12 11:00:00"), ("2017-06-19 23:00", "2017-06-20 07:00:00")):
        assert fc[pos[local(hour)]] == float(raw.loc[utc_ending, "forecast demand (MW)"]), hour
    day = idx[(idx >= local("2017-03-12")) & (idx < local("2017-03-13"))]
    assert len(day) == 23 and len(set(fc[[pos[t] for t in day]])) == 23
    mape = float(np.mean(np.abs(fc - demand) / demand))
    assert 0.017 < mape < 0.022, mape
    assert dem["forecast_mw"].isna().sum() == 116  # the file's MISSING cells, all outside the price window


def test_day_ahead_price_proxy_is_read_in_pacific_standard_time(day_ahead_price_proxy_csv, real_prices):
    """The proxy's DST-naive hour-ending labels are Pacific standard time all year: 8,760 real
    hours of 2017; label 3/12/2017 3:00 (02:00-03:00 PST) is 03:00 PDT. Read so, it agrees with the
    real-time price better in the daylight-time months than read as wall-clock hours, and the two
    readings agree before the DST switch."""
    proxy = read_day_ahead_price_proxy(day_ahead_price_proxy_csv)
    assert len(proxy) == 8760
    assert proxy.index[0] == local("2017-01-01 00:00") and proxy.index[-1] == local("2017-12-31 23:00")
    assert np.all(np.diff(proxy.index.as_unit("ns").asi8) == 3_600_000_000_000)
    raw = pd.read_csv(day_ahead_price_proxy_csv,
                      usecols=["Datetime (he)", "DA Price ($/kWh)"]).set_index("Datetime (he)")
    assert proxy[local("2017-03-12 03:00")] == raw.loc["3/12/2017 3:00", "DA Price ($/kWh)"]
    assert proxy[local("2017-07-01 12:00")] == raw.loc["7/1/2017 12:00", "DA Price ($/kWh)"]  # 11:00-12:00 PST
    idx = real_prices.index
    ours = pd.Series(align(proxy, idx, source="proxy", what="day-ahead price"), index=idx)
    rt = pd.Series(real_prices.to_numpy(), index=idx)
    wall = ours.copy()  # the wall-clock reading: each daylight-time hour one hour later than ours
    dst = np.array([t.dst() != pd.Timedelta(0) for t in idx])
    wall[dst] = ours.shift(1)[dst]
    summer = dst & np.isfinite(wall.to_numpy())
    corr = lambda x, m: float(rt[m].corr(x[m], method="spearman"))  # noqa: E731
    assert corr(ours, summer) > corr(wall, summer) + 0.03, (corr(ours, summer), corr(wall, summer))
    assert corr(ours, summer) > 0.65
    winter = ~dst
    assert corr(ours, winter) == corr(wall, winter)


def test_a_gap_a_duplicate_or_a_bad_cell_is_one_clear_error(tmp_path):
    """align names the first hour it lacks and how many; the readers name the line of a duplicated
    hour, a cell that is not a number, a time they cannot read, a missing column or file."""
    path = tmp_path / "demand.csv"
    rows = ["date_time,raw demand (MW),category,cleaned demand (MW),forecast demand (MW)"]
    rows += [f"2017-01-01 {h:02d}:00:00,1,OKAY,{100 + h},{200 + h}" for h in range(9, 20)]
    path.write_text("\n".join(rows) + "\n")
    dem = read_demand_forecast(path)
    assert dem.index[0] == local("2017-01-01 00:00") and dem["forecast_mw"].iloc[0] == 209.0
    want = pd.date_range(local("2017-01-01 00:00"), periods=12, freq="h")
    with pytest.raises(PriceDataError,
                       match=r"no day-ahead demand forecast for 2017-01-01 11:00:00-08:00 \(1 of the 12"):
        align(dem["forecast_mw"], want, source=str(path), what="day-ahead demand forecast")
    gap = rows[:4] + rows[5:]
    path.write_text("\n".join(gap) + "\n")
    with pytest.raises(PriceDataError, match=r"no demand for 2017-01-01 03:00:00-08:00"):
        align(read_demand_forecast(path)["demand_mw"], want[:10], source=str(path), what="demand")
    missing = rows[:3] + [rows[3].replace(",211", ",MISSING")] + rows[4:]
    path.write_text("\n".join(missing) + "\n")
    with pytest.raises(PriceDataError, match=r"no day-ahead demand forecast for 2017-01-01 02:00:00-08:00"):
        align(read_demand_forecast(path)["forecast_mw"], want[:10], source=str(path), what="day-ahead demand forecast")
    cases = {
        "dup": (rows + [rows[2]], r"lines 3 and 13 are the same hour"),
        "nan": (rows[:2] + [rows[2].replace(",210", ",abc")] + rows[3:],
                r"line 3: forecast demand \(MW\) 'abc' is not a number"),
        "time": (rows[:2] + ["2017-13-01 10:00:00,1,OKAY,1,1"] + rows[3:], r"line 3: date_time '2017-13-01 10:00:00'"),
        "column": ([rows[0].replace("forecast demand (MW)", "forecast")] + rows[1:],
                   r"missing column\(s\) \['forecast demand \(MW\)'\]"),
    }
    for name, (lines, msg) in cases.items():
        p = tmp_path / f"{name}.csv"
        p.write_text("\n".join(lines) + "\n")
        with pytest.raises(PriceDataError, match=msg):
            read_demand_forecast(p)
    proxy = tmp_path / "proxy.csv"
    proxy.write_text("Datetime (he),DA Price ($/kWh)\n1/1/2017 1:00,30.5\n1/1/2017 2:00,oops\n")
    with pytest.raises(PriceDataError, match=r"line 3: DA Price \(\$/kWh\) 'oops' is not a number"):
        read_day_ahead_price_proxy(proxy)
    proxy.write_bytes(b"Datetime (he),DA Price ($/kWh)\n1/1/2017 1:00,\xff\n")
    with pytest.raises(PriceDataError, match="not a UTF-8 text file"):
        read_day_ahead_price_proxy(proxy)
    with pytest.raises(PriceDataError, match="no such file"):
        read_demand_forecast(tmp_path / "absent.csv")


def test_a_day_ahead_value_is_known_from_the_start_of_the_day_before():
    """Day D's values may be used from local midnight of D - 1: also across the DST days."""
    hours = pd.DatetimeIndex([local("2017-01-01 00:00"), local("2017-01-01 23:00"), local("2017-03-12 03:00"),
                              local("2017-03-13 00:00"),
                              # 01:00 PDT, the first of two 01:00s
                              pd.Timestamp("2017-11-05 09:00", tz="UTC").tz_convert(TZ),
                              local("2017-11-06 05:00")])
    want = [local("2016-12-31"), local("2016-12-31"), local("2017-03-11"), local("2017-03-12"), local("2017-11-04"),
            local("2017-11-05")]
    assert list(known_from(hours)) == want
    for h, k in zip(hours, known_from(hours)):  # a local midnight, on the calendar day before the hour's
        assert (k.hour, k.minute) == (0, 0) and (h.tz_convert(TZ).date() - k.date()).days == 1


# ----------------------------------------------------------------------------- the conditioned price model
@pytest.fixture(scope="module")
def real_with_inputs(caiso_xlsx, demand_forecast_csv, day_ahead_price_proxy_csv):
    """The real CAISO prices with both day-ahead inputs, read as a config names them."""
    from fedcharge.config import PricesConfig
    from fedcharge.prices import load_prices

    cfg = PricesConfig(source="caiso", path=caiso_xlsx, day_ahead={
        "demand_forecast_path": demand_forecast_csv, "price_proxy_path": day_ahead_price_proxy_csv})
    return load_prices(cfg)


def test_the_conditioned_model_fits_training_hours_only_and_forecasts_better(real_with_inputs):
    """Fitted on the training hours: evaluation prices and evaluation-day inputs change nothing of
    the fit; on the evaluation hours its 3-12 h ahead forecast errs less than the plain model's."""
    from fedcharge.prices import PriceData
    from fedcharge.prices.day_ahead_model import DayAheadPriceModel

    prices = real_with_inputs
    model = prices.training_model()
    assert isinstance(model, DayAheadPriceModel) and model.columns == ("demand_forecast_mw", "price_proxy_usd_per_mwh")
    assert np.all(model.beta[1] > 0)  # a dearer day-ahead price means a dearer hour, at every hour
    ev = ~prices.is_train
    moved_prices = prices.series.where(~ev, prices.series * 3 + 50)
    moved_inputs = prices.day_ahead.mask(pd.Series(ev, index=prices.day_ahead.index), prices.day_ahead * 2, axis=0)
    other = PriceData(moved_prices, prices.region, prices.train_last_day_of_month, moved_inputs).training_model()
    assert np.array_equal(other.beta, model.beta) and other.base.ar_coefs == model.base.ar_coefs
    plain = PriceData(prices.series, prices.region, prices.train_last_day_of_month).training_model()
    p, idx = prices.prices_usd_per_mwh, prices.series.index
    origins = np.flatnonzero(ev)[48:-13:5]
    err = {"plain": [], "day-ahead": []}
    for t in origins:
        truth = np.clip(p[t + 3 : t + 13], -150, 300)
        for name, m in (("plain", plain), ("day-ahead", model)):
            f = m.conditional_mean(p[t - 47 : t + 1], idx[t - 47 : t + 1], idx[t + 3 : t + 13])
            err[name].append(np.abs(np.clip(f, -150, 300) - truth).mean())
    assert np.mean(err["day-ahead"]) < 0.95 * np.mean(err["plain"]), {k: np.mean(v) for k, v in err.items()}


def test_no_forecast_reads_the_future(real_with_inputs):
    """The forecast made at hour t, and the state built from it, are unchanged when every price after
    t and every input of the days after t's next day move; an input of t's next day does move it."""
    from fedcharge.config import load_config
    from fedcharge.evaluation.play import evaluation_env
    from fedcharge.evaluation.sessions import draw_sessions

    prices = real_with_inputs
    model = prices.training_model()
    p, idx = prices.prices_usd_per_mwh, prices.series.index
    t = int(np.flatnonzero(~prices.is_train)[100])
    day = idx[t].tz_convert(TZ).date()
    later = np.array([ts.tz_convert(TZ).date() > day + pd.Timedelta(days=1) for ts in idx])
    moved = model.with_inputs(_moved(prices.day_ahead, later, 1.7, 300))
    q = np.where(np.arange(len(p)) > t, p * -2 + 40, p)
    first, steps, horizon = t - 30, 31, 40  # origins t-30 .. t, each 40 h ahead: reaches two days on
    a = model.rolling_conditional_mean(p, idx, first, steps, horizon)
    b = moved.rolling_conditional_mean(q, idx, first, steps, horizon)
    assert np.array_equal(a, b)
    nextday = np.array([ts.tz_convert(TZ).date() == day + pd.Timedelta(days=1) for ts in idx])
    bumped = model.with_inputs(_moved(prices.day_ahead, nextday, 1.7, 300))
    assert not np.array_equal(a[-1], bumped.rolling_conditional_mean(p, idx, first, steps, horizon)[-1])
    # the state: an evaluation session's observations up to step k with the future moved
    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "quality.yaml")
    session = draw_sessions(cfg, prices, "eval", 1, seed=3)["standard"][0]
    env = evaluation_env(cfg, prices)
    k = session.duration_h // 2
    t_k = pd.Timestamp(session.start_time).tz_convert(TZ) + pd.Timedelta(hours=k)

    def states(env, sess):
        out = [env.reset(options={"session": sess})[0]]
        for _ in range(k):
            out.append(env.step(np.array([0.0]))[0])
        return np.stack(out)

    before = states(env, session)
    fut = session.history_h + k + 1
    shifted = dataclass_replace(session, prices_usd_per_mwh=np.concatenate(
        [session.prices_usd_per_mwh[:fut], session.prices_usd_per_mwh[fut:] + 77.0]))
    far = np.array([ts.tz_convert(TZ).date() > t_k.date() + pd.Timedelta(days=1) for ts in idx])
    env.price_model = model.with_inputs(_moved(prices.day_ahead, far, 3.0, 0.0))
    assert np.array_equal(before, states(env, shifted))


def _moved(inputs: pd.DataFrame, where: np.ndarray, scale: float, offset: float) -> pd.DataFrame:
    """``inputs`` with the rows at ``where`` scaled and offset."""
    return inputs.mask(pd.Series(where, index=inputs.index), inputs * scale + offset, axis=0)


def dataclass_replace(obj, **kw):
    import dataclasses

    return dataclasses.replace(obj, **kw)


def test_synthetic_training_days_carry_inputs_of_training_days(real_with_inputs):
    """Each synthetic day's inputs are one training day's (same weekday kind), never an evaluation
    day's; its prices carry their shift; the forecast model is the real fit bound to those inputs."""
    prices = real_with_inputs
    syn = prices.synthetic_training_prices(60, seed=5)
    assert syn.day_ahead is not None and syn.day_ahead.index.equals(syn.series.index)
    assert np.all(syn.is_train)
    real = prices.day_ahead.copy()
    real.index = real.index.tz_convert(TZ)
    by_day = {d.date(): rows.to_numpy() for d, rows in real.groupby(real.index.tz_localize(None).normalize())}
    train_days = {d.date() for d in prices.days("train")}
    local = syn.day_ahead.copy()
    local.index = local.index.tz_convert(TZ)
    for d, rows in local.groupby(local.index.tz_localize(None).normalize()):
        if len(rows) != 24:
            continue
        match = [src for src, v in by_day.items() if v.shape == rows.shape and np.array_equal(v, rows.to_numpy())]
        assert match and all(m in train_days for m in match), d
        assert all((m.weekday() >= 5) == (d.day_of_week >= 5) for m in match), d
    model, bound = prices.training_model(), syn.training_model()
    assert np.array_equal(bound.beta, model.beta) and bound.base is model.base
    assert prices.synthetic_training_prices(60, seed=5) is syn
    again = type(prices)(prices.series, prices.region, prices.train_last_day_of_month, prices.day_ahead)
    assert np.array_equal(again.synthetic_training_prices(60, seed=5).series.to_numpy(), syn.series.to_numpy())


def test_day_ahead_config_needs_real_prices_and_an_input(tmp_path):
    from fedcharge.config import ConfigError, PricesConfig, load_config

    with pytest.raises(ValueError, match="needs prices.source: caiso"):
        PricesConfig(day_ahead={"price_proxy_path": "x.csv"})
    with pytest.raises(ValueError, match="needs demand_forecast_path or price_proxy_path"):
        PricesConfig(source="caiso", path="p.xlsx", day_ahead={})
    cfg_file = tmp_path / "sub" / "c.yaml"
    cfg_file.parent.mkdir()
    cfg_file.write_text("prices:\n  source: caiso\n  path: p.xlsx\n  day_ahead:\n    price_proxy_path: ../da.csv\n")
    cfg = load_config(cfg_file)
    assert cfg.prices.day_ahead.price_proxy_path == (tmp_path / "da.csv").resolve()
    with pytest.raises(ConfigError):
        cfg_file.write_text("prices:\n  source: caiso\n  path: p.xlsx\n  day_ahead:\n    proxy: da.csv\n")
        load_config(cfg_file)


def test_the_mpc_uses_the_inputs_and_mpc_prices_only_does_not(real_with_inputs):
    """With day-ahead inputs, ``mpc`` forecasts with the conditioned model and ``mpc_prices_only``
    with the plain training-hours model: their plans differ on an evaluation session."""
    from fedcharge.config import load_config
    from fedcharge.evaluation.controllers import make_reference_controller
    from fedcharge.evaluation.play import evaluation_env, play_session
    from fedcharge.evaluation.sessions import draw_sessions
    from fedcharge.prices.day_ahead_model import DayAheadPriceModel
    from fedcharge.prices.model import PriceModel

    prices = real_with_inputs
    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "quality.yaml")
    mpc = make_reference_controller("mpc", cfg, prices)
    plain = make_reference_controller("mpc_prices_only", cfg, prices)
    assert (mpc.name, plain.name) == ("mpc", "mpc_prices_only")
    assert isinstance(mpc.forecaster.model, DayAheadPriceModel) and type(plain.forecaster.model) is PriceModel
    env = evaluation_env(cfg, prices)
    sessions = draw_sessions(cfg, prices, "eval", 8, seed=4)["standard"]
    a = [play_session(mpc, env, s)["reward"] for s in sessions]
    b = [play_session(plain, env, s)["reward"] for s in sessions]
    assert a != b
