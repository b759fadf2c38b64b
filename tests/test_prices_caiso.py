"""CAISO readers: the real 2017 workbook, DST, the split, OASIS CSVs, malformed input."""

from __future__ import annotations

import io
import warnings
import zipfile
from pathlib import Path

import numpy as np
import openpyxl
import pandas as pd
import pytest

from fedcharge.prices import PriceData, PriceDataError, PriceRepairWarning, caiso
from fedcharge.prices.caiso import (
    list_regions,
    load_caiso_series,
    parse_workbook_frame,
    read_caiso_workbook,
    read_oasis_lmp_csv,
)

TZ = "America/Los_Angeles"
PGAE = "DLAP_PGAE-APND"
HEADER = ["TRADE_DATE", "TRADE_HOUR", "LOAD_AGGREGATE_POINT", "PRICE", "ENERGY", "CONGESTION", "LOSS"]


# ----------------------------------------------------------------------------- real file
@pytest.fixture(scope="session")
def real_frame(caiso_xlsx) -> pd.DataFrame:
    return read_caiso_workbook(caiso_xlsx)


@pytest.fixture(scope="session")
def pgae(caiso_xlsx) -> pd.Series:
    return load_caiso_series(caiso_xlsx, PGAE)


def test_real_file_regions_and_counts(caiso_xlsx, real_frame):
    regions = list_regions(caiso_xlsx)
    assert regions == sorted([
        "DLAP_PGAE-APND", "DLAP_SCE-APND", "DLAP_SDGE-APND", "DLAP_VEA-APND", "ELAP_AZPS-APND",
        "ELAP_NEVP-APND", "ELAP_PACE-APND", "ELAP_PACW-APND", "ELAP_PSEI-APND",
    ])
    # 36,720 rows less the 9 blank HE24 rows of the DST day
    assert len(real_frame) == 36_720 - 9
    assert real_frame.groupby("region").size().eq(4079).all()


def test_real_series_shape_and_summary(pgae):
    assert len(pgae) == 4079
    assert pgae.dtype == np.float64
    assert str(pgae.index.tz) == TZ
    assert not pgae.isna().any()
    assert pgae.index[0] == pd.Timestamp("2017-01-01 00:00", tz=TZ)
    assert pgae.index[-1] == pd.Timestamp("2017-06-19 23:00", tz=TZ)
    steps = np.diff(pgae.index.as_unit("ns").asi8)
    assert np.all(steps == 3_600_000_000_000)  # continuous real hours
    # data/README.md summary for DLAP_PGAE-APND
    assert pgae.mean() == pytest.approx(25.20, abs=0.005)
    assert pgae.std(ddof=0) == pytest.approx(39.75, abs=0.01)
    assert pgae.min() == pytest.approx(-55.20, abs=0.005)
    assert pgae.max() == pytest.approx(905.04, abs=0.005)
    assert (pgae < 0).mean() == pytest.approx(0.105, abs=0.0005)
    # README's mean by TRADE_HOUR: HE1 = local 00:00 (before DST) ... HE20 = 19:00
    by_he = pgae.groupby(pgae.index.hour).mean()
    assert by_he[0] == pytest.approx(19.30, abs=0.2)
    assert by_he[19] == pytest.approx(56.38, abs=0.2)


def test_real_dst_day_has_23_real_hours(real_frame, pgae):
    day = pgae["2017-03-12"]
    assert len(day) == 23
    assert 2 not in set(day.index.hour)  # 02:00 does not exist that day
    assert list(day.index.hour[:3]) == [0, 1, 3]
    # the file holds HE1..HE23 that day (HE24 blank): HE k is the k-th real hour
    f = real_frame[(real_frame.region == PGAE) & (real_frame.trade_date == pd.Timestamp("2017-03-12"))]
    assert sorted(f.trade_hour) == list(range(1, 24))
    he3 = f[f.trade_hour == 3]
    assert he3.time.iloc[0] == pd.Timestamp("2017-03-12 03:00", tz=TZ)
    assert he3.time.iloc[0].tz_convert("UTC") == pd.Timestamp("2017-03-12 10:00", tz="UTC")
    assert day.iloc[2] == pytest.approx(he3.price.iloc[0])
    # known prices on both sides of the jump
    assert day.iloc[0] == pytest.approx(5.9, abs=0.05)
    assert day.iloc[-1] == pytest.approx(21.0, abs=0.05)
    assert len(pgae["2017-03-11"]) == 24 and len(pgae["2017-03-13"]) == 24


def test_real_split_counts_every_region(caiso_xlsx, real_frame):
    for region in list_regions(caiso_xlsx):
        s = load_caiso_series(caiso_xlsx, region)
        d = PriceData(series=s, region=region)
        assert len(d.days("train")) == 119
        assert len(d.days("eval")) == 51
        assert int(d.is_train.sum()) == 2855
        assert int((~d.is_train).sum()) == 1224
        assert len(s) == 4079
    d = PriceData(series=load_caiso_series(caiso_xlsx, PGAE))
    june = d.series.index.month == 6
    assert d.is_train[june].all()  # June 1..19 all train
    assert d.train_mean_usd_per_mwh == pytest.approx(26.60, abs=0.01)


def test_unknown_region_lists_available(caiso_xlsx):
    with pytest.raises(PriceDataError,
                       match=r"prices.region = 'NOPE' is not in the file; available: DLAP_PGAE-APND, DLAP_SCE-APND"):
        load_caiso_series(caiso_xlsx, "NOPE")


# ----------------------------------------------------------------------------- synthetic workbooks
def _rows(days=("2017-03-11", "2017-03-12"), regions=("A", "B")) -> list[list]:
    out = []
    for d in days:
        n = 23 if d == "2017-03-12" else 24
        for he in range(1, 25):
            for k, r in enumerate(regions):
                price = None if he > n else 10.0 * k + he + (100 if d == "2017-03-12" else 0)
                out.append([pd.Timestamp(d).to_pydatetime(), he, r, price, price, 0.0, None if price is None else 0.0])
    return out


def _write_report(path: Path, rows: list[list], header=HEADER) -> Path:
    wb = openpyxl.Workbook()
    ws = wb.active
    for j, h in enumerate(header):
        ws.cell(row=11, column=2 + j, value=h)
    for i, row in enumerate(rows):
        for j, v in enumerate(row):
            if v is not None:
                ws.cell(row=13 + i, column=2 + j, value=v)
    wb.save(path)
    return path


def test_synthetic_workbook_dst_mapping_and_cache(tmp_path, monkeypatch):
    path = _write_report(tmp_path / "r.xlsx", _rows())
    cache = tmp_path / "cache"
    s = load_caiso_series(path, "B", cache_dir=cache)
    assert len(s) == 24 + 23
    day = s["2017-03-12"]
    # HE1, HE2, HE3 -> 00:00 PST, 01:00 PST, 03:00 PDT
    assert list(day.index[:3]) == [pd.Timestamp("2017-03-12 00:00", tz=TZ), pd.Timestamp("2017-03-12 01:00", tz=TZ),
                                   pd.Timestamp("2017-03-12 03:00", tz=TZ)]
    assert day.iloc[2] == 113.0 and day.iloc[-1] == 133.0  # B: 10 + HE + 100
    assert len(list(cache.glob("caiso_workbook_*.pkl"))) == 1
    # a second read comes from the pickle, not from Excel
    monkeypatch.setattr(pd, "read_excel", lambda *a, **k: (_ for _ in ()).throw(AssertionError("read_excel called")))
    s2 = load_caiso_series(path, "B", cache_dir=cache)
    pd.testing.assert_series_equal(s, s2)


def test_workbook_missing_column(tmp_path):
    rows = [r[:3] + r[4:] for r in _rows()]
    path = _write_report(tmp_path / "m.xlsx", rows, header=[h for h in HEADER if h != "PRICE"])
    with pytest.raises(PriceDataError, match=r"m\.xlsx: missing column\(s\) \['PRICE'\]"):
        load_caiso_series(path, "A", cache_dir=False)


def test_workbook_text_in_price(tmp_path):
    rows = _rows()
    rows[5][3] = "n/a"  # 2017-03-11 HE3 region B, Excel row 18
    path = _write_report(tmp_path / "t.xlsx", rows)
    with pytest.raises(PriceDataError, match=r"t\.xlsx: row 18 \(2017-03-11 HE3\): PRICE 'n/a' is not a number"):
        load_caiso_series(path, "A", cache_dir=False)


def test_workbook_duplicated_hour(tmp_path):
    rows = _rows()
    rows[2] = list(rows[0])  # row 15 repeats row 13: HE1 of region A twice, HE2 missing
    path = _write_report(tmp_path / "d.xlsx", rows)
    with pytest.raises(PriceDataError,
                       match=r"\[A\]: duplicated hour 2017-03-11 00:00:00-08:00 \(row 13 .* and row 15"):
        load_caiso_series(path, "A", cache_dir=False)
    load_caiso_series(path, "B", cache_dir=False)  # the other region is fine


def test_workbook_gap_errors_or_is_repaired(tmp_path):
    rows = _rows()
    for i in (8, 10):  # region A, 2017-03-11 HE5 and HE6 missing (rows removed)
        rows[i] = [None] * 7
    path = _write_report(tmp_path / "g.xlsx", rows)
    with pytest.raises(PriceDataError, match=r"gap of 2 missing hour\(s\) after 2017-03-11 03:00:00-08:00 \(row 19"):
        load_caiso_series(path, "A", cache_dir=False)
    with pytest.raises(PriceDataError, match="gap of 2"):
        load_caiso_series(path, "A", cache_dir=False, fill_gaps_max_h=1)
    with pytest.warns(PriceRepairWarning, match=r"filled 2 missing hour\(s\) in 1 gap"):
        s = load_caiso_series(path, "A", cache_dir=False, fill_gaps_max_h=2)
    assert len(s) == 47 and not s.isna().any()
    assert s[pd.Timestamp("2017-03-11 04:00", tz=TZ)] == pytest.approx(5.0)  # linear between HE4 = 4 and HE7 = 7
    assert s[pd.Timestamp("2017-03-11 05:00", tz=TZ)] == pytest.approx(6.0)


def test_blank_price_is_an_error_naming_the_row(tmp_path):
    rows = _rows()
    rows[0][3] = None  # A 2017-03-11 HE1, Excel row 13
    path = _write_report(tmp_path / "b.xlsx", rows)
    with pytest.raises(PriceDataError, match=r"price missing or not a number at row 13 \(2017-03-11 HE1\)"):
        load_caiso_series(path, "A", cache_dir=False)


def test_price_on_nonexistent_dst_hour_is_an_error(tmp_path):
    rows = _rows()
    idx = next(i for i, r in enumerate(rows) if str(r[0].date()) == "2017-03-12" and r[1] == 24 and r[2] == "A")
    rows[idx][3] = 1.0
    path = _write_report(tmp_path / "x.xlsx", rows)
    with pytest.raises(PriceDataError, match=r"2017-03-12 has 23 hours but HE24 holds a price"):
        load_caiso_series(path, "A", cache_dir=False)


def test_workbook_layout_csv(tmp_path):
    df = pd.DataFrame(_rows(), columns=HEADER)
    df["TRADE_DATE"] = df["TRADE_DATE"].map(lambda d: d.strftime("%Y-%m-%d"))
    p = tmp_path / "report.csv"
    df.to_csv(p, index=False)
    s = load_caiso_series(p, "A")
    assert len(s) == 47 and s["2017-03-12"].iloc[2] == 103.0


def test_parse_frame_bad_hour_label():
    raw = pd.DataFrame([[pd.Timestamp("2017-01-01"), 26, "A", 1.0, 1.0, 0.0, 0.0]], columns=HEADER)
    with pytest.raises(PriceDataError, match=r"row 12: TRADE_HOUR 26 is not an hour-ending"):
        parse_workbook_frame(raw, source="f")


def test_unknown_suffix_and_missing_file(tmp_path):
    p = tmp_path / "prices.parquet"
    p.write_bytes(b"x")
    with pytest.raises(PriceDataError, match="unknown price file type"):
        load_caiso_series(p, "A")
    with pytest.raises(PriceDataError, match="no such file"):
        load_caiso_series(tmp_path / "absent.xlsx", "A")


# ----------------------------------------------------------------------------- OASIS CSV
OASIS_HEADER = ("INTERVALSTARTTIME_GMT,INTERVALENDTIME_GMT,OPR_DT,OPR_HR,OPR_INTERVAL,NODE_ID_XML,NODE_ID,NODE,"
                "MARKET_RUN_ID,LMP_TYPE,XML_DATA_ITEM,PNODE_RESMRID,GRP_TYPE,POS,MW,GROUP")
_ITEMS = {"LMP": "LMP_PRC", "MCE": "LMP_ENE_PRC", "MCC": "LMP_CONG_PRC", "MCL": "LMP_LOSS_PRC", "MGHG": "LMP_GHG_PRC"}


def oasis_dam_csv(node: str, start_utc: str, hours: int, price=lambda i: 20.0 + i) -> str:
    """A PRC_LMP (DAM) CSV in the OASIS layout: 5 LMP_TYPE rows per hour, rows grouped by type."""
    lines = [OASIS_HEADER]
    t0 = pd.Timestamp(start_utc)
    for typ, item in _ITEMS.items():
        for i in range(hours):
            a, b = t0 + pd.Timedelta(hours=i), t0 + pd.Timedelta(hours=i + 1)
            loc = a.tz_convert(TZ)
            v = price(i) if typ == "LMP" else (0.5 if typ == "MCL" else 0.0)
            lines.append(
                f"{a:%Y-%m-%dT%H:%M:%S}-00:00,{b:%Y-%m-%dT%H:%M:%S}-00:00,{loc:%Y-%m-%d},{loc.hour + 1},0,"
                f"{node},{node},{node},DAM,{typ},{item},{node},ALL,1,{v},1"
            )
    return "\n".join(lines) + "\n"


def test_oasis_dam_csv_across_dst(tmp_path):
    # local 2017-03-11 00:00 PST = 08:00 UTC; 71 real hours to 2017-03-14 00:00 PDT
    p = tmp_path / "lmp.csv"
    p.write_text(oasis_dam_csv(PGAE, "2017-03-11T08:00:00Z", 71))
    s = read_oasis_lmp_csv(p)
    assert len(s) == 71 and s.name == PGAE
    assert s.index[0] == pd.Timestamp("2017-03-11 00:00", tz=TZ)
    assert len(s["2017-03-12"]) == 23
    assert s.to_numpy() == pytest.approx(20.0 + np.arange(71))  # LMP rows only, in time order
    assert load_caiso_series(p, PGAE).equals(s)
    with pytest.raises(PriceDataError, match=r"'X' is not in the file; available: DLAP_PGAE-APND"):
        load_caiso_series(p, "X")


def test_oasis_zip_and_subhourly_average(tmp_path):
    # PRC_INTVL_LMP layout: VALUE column, 5-minute intervals -> hourly means
    header = OASIS_HEADER.replace(",MW,", ",VALUE,")
    lines = [header]
    t0 = pd.Timestamp("2017-01-01T08:00:00Z")
    for i in range(36):
        a, b = t0 + pd.Timedelta(minutes=5 * i), t0 + pd.Timedelta(minutes=5 * (i + 1))
        lines.append(f"{a:%Y-%m-%dT%H:%M:%S}-00:00,{b:%Y-%m-%dT%H:%M:%S}-00:00,2017-01-01,1,{i % 12 + 1},"
                     f"N,N,N,RTM,LMP,LMP_PRC,N,ALL,1,{float(i)},1")
        lines.append(f"{a:%Y-%m-%dT%H:%M:%S}-00:00,{b:%Y-%m-%dT%H:%M:%S}-00:00,2017-01-01,1,{i % 12 + 1},"
                     f"N,N,N,RTM,MCC,LMP_CONG_PRC,N,ALL,1,999.0,1")
    zp = tmp_path / "rtm.zip"
    with zipfile.ZipFile(zp, "w") as zf:
        zf.writestr("20170101_20170101_PRC_INTVL_LMP_RTM_LMP_v1.csv", "\n".join(lines) + "\n")
    s = read_oasis_lmp_csv(zp)
    assert list(s.index.hour) == [0, 1, 2]
    assert s.to_numpy() == pytest.approx([5.5, 17.5, 29.5])


def test_oasis_malformed(tmp_path):
    good = oasis_dam_csv("N", "2017-01-01T08:00:00Z", 5)
    p = tmp_path / "bad.csv"
    p.write_text(good.replace("INTERVALSTARTTIME_GMT", "START"))
    with pytest.raises(PriceDataError, match=r"missing column\(s\) \['INTERVALSTARTTIME_GMT'\]"):
        read_oasis_lmp_csv(p)
    lines = good.splitlines()
    lines[3] = lines[3].replace(",22.0,", ",abc,")
    p.write_text("\n".join(lines))
    with pytest.raises(PriceDataError, match=r"bad\.csv: line 4 .*MW 'abc' is not a number"):
        read_oasis_lmp_csv(p)
    lines = good.splitlines()
    lines.insert(3, lines[2])  # duplicated hour
    p.write_text("\n".join(lines))
    with pytest.raises(PriceDataError, match="duplicated hour 2017-01-01 01:00:00-08:00"):
        read_oasis_lmp_csv(p)
    lines = good.splitlines()
    del lines[3]  # a gap of 1 hour
    p.write_text("\n".join(lines))
    with pytest.raises(PriceDataError, match=r"gap of 1 missing hour"):
        read_oasis_lmp_csv(p)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        s = read_oasis_lmp_csv(p, fill_gaps_max_h=1)
    assert any(issubclass(x.category, PriceRepairWarning) for x in w)
    assert s.to_numpy() == pytest.approx([20.0, 21.0, 22.0, 23.0, 24.0])


def test_oasis_error_zip_is_reported():
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("INVALID_REQUEST.xml", "<m:OASISReport><m:ERR_CODE>1000</m:ERR_CODE>"
                                           "<m:ERR_DESC>No data returned for the specified selection</m:ERR_DESC>"
                                           "</m:OASISReport>")
    with pytest.raises(PriceDataError, match="OASIS error 1000: No data returned for the specified selection"):
        caiso.read_oasis_zip_bytes(buf.getvalue(), source="req")


def test_series_csv_without_utc_offsets_is_refused_not_read_as_utc(tmp_path):
    """A plain series CSV names no zone: naive times are refused (read as UTC they put every price 8 h off)."""
    from fedcharge.prices.caiso import load_caiso_series

    hours = pd.date_range("2017-01-01", periods=48, freq="h", tz="America/Los_Angeles")
    prices = np.arange(48.0)
    good, naive = tmp_path / "good.csv", tmp_path / "naive.csv"
    pd.DataFrame({"time": [t.isoformat() for t in hours], "price_usd_per_mwh": prices}).to_csv(good, index=False)
    pd.DataFrame({"time": [t.strftime("%Y-%m-%d %H:%M") for t in hours], "price_usd_per_mwh": prices}).to_csv(
        naive, index=False)
    s = load_caiso_series(good)
    assert s.index[0] == pd.Timestamp("2017-01-01 00:00", tz="America/Los_Angeles") and s.iloc[0] == 0.0
    with pytest.raises(PriceDataError, match=r"line 2: time '2017-01-01 00:00' has no UTC offset"):
        load_caiso_series(naive)
    utc = tmp_path / "utc.csv"  # Z is an offset
    pd.DataFrame({"time": [t.tz_convert("UTC").strftime("%Y-%m-%dT%H:%MZ") for t in hours],
                  "price_usd_per_mwh": prices}).to_csv(utc, index=False)
    pd.testing.assert_series_equal(load_caiso_series(utc), s, check_names=False)
