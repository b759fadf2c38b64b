"""Day-ahead inputs: the two readers on the real files (DST-correct alignment onto the CAISO price
series' local hours), their errors, and what is known when."""

from __future__ import annotations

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
    raw = pd.read_csv(day_ahead_price_proxy_csv, usecols=["Datetime (he)", "DA Price ($/kWh)"]).set_index("Datetime (he)")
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
    with pytest.raises(PriceDataError, match=r"no day-ahead demand forecast for 2017-01-01 11:00:00-08:00 \(1 of the 12"):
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
        "nan": (rows[:2] + [rows[2].replace(",210", ",abc")] + rows[3:], r"line 3: forecast demand \(MW\) 'abc' is not a number"),
        "time": (rows[:2] + ["2017-13-01 10:00:00,1,OKAY,1,1"] + rows[3:], r"line 3: date_time '2017-13-01 10:00:00'"),
        "column": ([rows[0].replace("forecast demand (MW)", "forecast")] + rows[1:], r"missing column\(s\) \['forecast demand \(MW\)'\]"),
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
                              local("2017-03-13 00:00"), pd.Timestamp("2017-11-05 09:00", tz="UTC").tz_convert(TZ),  # 01:00 PDT, the first of two 01:00s
                              local("2017-11-06 05:00")])
    want = [local("2016-12-31"), local("2016-12-31"), local("2017-03-11"), local("2017-03-12"), local("2017-11-04"),
            local("2017-11-05")]
    assert list(known_from(hours)) == want
    for h, k in zip(hours, known_from(hours)):  # a local midnight, on the calendar day before the hour's
        assert (k.hour, k.minute) == (0, 0) and (h.tz_convert(TZ).date() - k.date()).days == 1
