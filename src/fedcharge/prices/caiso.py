"""Readers for CAISO price files: the Load Settlement Price Report workbook and OASIS LMP CSVs.

Every reader returns prices in $/MWh as float64 on a tz-aware hourly DatetimeIndex
(``America/Los_Angeles`` by default), each entry stamped with the *start* of its
hour, consecutive entries being consecutive real hours.

Hour-ending convention (workbook). ``TRADE_HOUR`` k (1..24, 23 on the spring
DST day, 25 on the fall-back day) is the k-th real hour of the trading day:
it starts at local midnight + (k - 1) real hours. The shared 2017 file confirms
this numbering: on 2017-03-12 the labels 1..23 hold prices and HE24 is blank
(were the labels wall-clock, HE3 would be the blank one). So HE1 = 00:00 PST,
HE2 = 01:00 PST, HE3 = 03:00 PDT, ..., HE23 = 23:00 PDT; the 02:00 wall-clock
hour, which does not exist, is never invented. The conversion goes through UTC,
so nothing is shifted. A blank row whose label is past the day's length (the
DST day's HE24) is dropped; a *price* on such a label is an error.

OASIS CSVs carry ``INTERVALSTARTTIME_GMT`` (UTC), which is used directly: the column's name
states the zone, so a value written without an offset there is UTC by definition, not a guess.
A plain series CSV (``time,price_usd_per_mwh``) names no zone: a time without a UTC offset is
refused (:func:`read_series_csv`), never read as UTC or local time.
Sub-hourly intervals (``PRC_INTVL_LMP`` 5-minute, ``PRC_RTPD_LMP`` 15-minute)
are averaged to hours (unweighted mean of the intervals that start in the hour,
which is the time-weighted mean for equal intervals).

Reading the 2.4 MB workbook takes ~2 s; the raw sheet is cached as a pickle
keyed by the file's sha256 under ``$FEDCHARGE_CACHE`` (default
``~/.cache/fedcharge``), and memoised in-process.
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
import re
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd

from fedcharge.prices.errors import PriceDataError, finalize_hourly

DEFAULT_TZ = "America/Los_Angeles"
WORKBOOK_COLUMNS = ["TRADE_DATE", "TRADE_HOUR", "LOAD_AGGREGATE_POINT", "PRICE", "ENERGY", "CONGESTION", "LOSS"]
WORKBOOK_REQUIRED = ["TRADE_DATE", "TRADE_HOUR", "LOAD_AGGREGATE_POINT", "PRICE"]
#: pd.read_excel(header=10) puts Excel row 12 at index 0
_EXCEL_ROW_OFFSET = 12
_CACHE_VERSION = 3
OASIS_PRICE_COLUMNS = ("MW", "VALUE", "PRC")


def cache_dir_default() -> Path:
    """``$FEDCHARGE_CACHE`` or ``~/.cache/fedcharge``."""
    env = os.environ.get("FEDCHARGE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "fedcharge"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _check_file(path: Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise PriceDataError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise PriceDataError(f"{path}: the file is empty (0 bytes)")
    return path


def _raw_workbook_cached(path_str: str, sha: str, cache_dir_str: str) -> pd.DataFrame:
    """The workbook's raw frame: from its pickled copy in ``cache_dir_str`` (keyed by the file's
    SHA-256) when there is one, else read with openpyxl and pickled there ("": no cache folder)."""
    cache_file = Path(cache_dir_str) / f"caiso_workbook_v{_CACHE_VERSION}_{sha[:32]}.pkl" if cache_dir_str else None
    if cache_file is not None and cache_file.is_file():
        try:
            with open(cache_file, "rb") as f:
                return pickle.load(f)
        except Exception:  # a corrupt cache is re-read from the source
            pass
    try:
        raw = pd.read_excel(path_str, header=10, keep_default_na=False, na_values=[""])
        # the report's columns are B..H under a header on Excel row 11; column A is empty
        raw = raw.loc[:, [c for c in raw.columns if not (str(c).startswith("Unnamed") and raw[c].isna().all())]]
    except Exception as exc:  # openpyxl raises many kinds
        raise PriceDataError(f"{path_str}: cannot read as an Excel workbook: {exc}") from exc
    if cache_file is not None:
        try:
            cache_file.parent.mkdir(parents=True, exist_ok=True)
            tmp = cache_file.with_suffix(f".tmp{os.getpid()}")
            with open(tmp, "wb") as f:
                pickle.dump(raw, f, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, cache_file)
        except OSError as exc:
            warnings.warn(f"could not write the price cache {cache_file}: {exc}", stacklevel=2)
    return raw


def parse_workbook_frame(raw: pd.DataFrame, *, source: str = "<frame>", tz: str = DEFAULT_TZ,
                         row_offset: int = _EXCEL_ROW_OFFSET) -> pd.DataFrame:
    """Tidy a raw Load Settlement Price Report sheet (``pd.read_excel(header=10, usecols="B:H")``).

    Returns columns ``time`` (tz-aware start of hour), ``region``, ``price``,
    ``energy``, ``congestion``, ``loss`` (float64, NaN where absent), ``trade_date``,
    ``trade_hour``, ``row`` (the Excel row number, or CSV line, for messages).
    Blank rows are dropped; a blank row on a label past the day's length is dropped.
    Raises :class:`PriceDataError` on missing columns, bad dates/hours, text in
    a price column. Missing prices are kept as NaN (the series check reports them).
    """
    raw = raw.dropna(how="all")
    missing = [c for c in WORKBOOK_REQUIRED if c not in raw.columns]
    if missing:
        raise PriceDataError(
            f"{source}: missing column(s) {missing}; found {list(map(str, raw.columns))} "
            f"(expected the header on Excel row 11, columns B..H: {WORKBOOK_COLUMNS})"
        )
    rows = raw.index.to_numpy() + row_offset
    out = pd.DataFrame({"row": rows})

    # dates
    dates = pd.to_datetime(raw["TRADE_DATE"], errors="coerce")
    bad = np.flatnonzero(dates.isna().to_numpy())
    if len(bad):
        i = int(bad[0])
        raise PriceDataError(f"{source}: row {rows[i]}: TRADE_DATE {raw['TRADE_DATE'].iloc[i]!r} is not a date")
    dates = (dates.dt.normalize().dt.tz_localize(None) if getattr(dates.dt, "tz", None) is not None
             else dates.dt.normalize())

    # hours
    hours = pd.to_numeric(raw["TRADE_HOUR"], errors="coerce").to_numpy(dtype=np.float64)
    bad = np.flatnonzero(~np.isfinite(hours) | (hours != np.round(hours)) | (hours < 1) | (hours > 25))
    if len(bad):
        i = int(bad[0])
        raise PriceDataError(
            f"{source}: row {rows[i]}: TRADE_HOUR {raw['TRADE_HOUR'].iloc[i]} is not an hour-ending 1..25"
        )
    hours = hours.astype(np.int64)

    # numeric columns: text is an error, blank is NaN
    for col in ["PRICE", "ENERGY", "CONGESTION", "LOSS"]:
        if col not in raw.columns:
            out[col.lower()] = np.nan
            continue
        s = raw[col]
        if pd.api.types.is_numeric_dtype(s.dtype):
            out[col.lower()] = s.to_numpy(dtype=np.float64)
            continue
        num = pd.to_numeric(s, errors="coerce")
        blank = s.isna() | s.astype(str).str.strip().eq("")
        text = num.isna() & ~blank
        if text.any():
            i = int(np.flatnonzero(text.to_numpy())[0])
            raise PriceDataError(
                f"{source}: row {rows[i]} ({dates.iloc[i].date()} HE{hours[i]}): {col} {s.iloc[i]!r} is not a number"
            )
        out[col.lower()] = num.to_numpy(dtype=np.float64)

    region = raw["LOAD_AGGREGATE_POINT"]
    if region.isna().any():
        i = int(np.flatnonzero(region.isna().to_numpy())[0])
        raise PriceDataError(f"{source}: row {rows[i]}: LOAD_AGGREGATE_POINT is blank")
    out["region"] = region.astype(str).str.strip().to_numpy()
    out["trade_date"] = dates.to_numpy()
    out["trade_hour"] = hours

    # hour-ending -> real start of hour, through UTC
    udays = pd.DatetimeIndex(pd.unique(dates))
    mid = udays.tz_localize(tz, nonexistent="shift_forward", ambiguous=False)
    nxt = (udays + pd.Timedelta(days=1)).tz_localize(tz, nonexistent="shift_forward", ambiguous=False)
    day_len = dict(zip(udays, ((nxt - mid) // pd.Timedelta(hours=1)).astype(int)))
    mid_utc = dict(zip(udays, mid.tz_convert("UTC")))
    dl = np.array([day_len[d] for d in dates], dtype=np.int64)
    start_utc = pd.DatetimeIndex([mid_utc[d] for d in dates]) + pd.to_timedelta(hours - 1, unit="h")
    out["time"] = start_utc.tz_convert(tz).as_unit("ns")

    past_end = hours > dl
    if past_end.any():
        has_price = past_end & np.isfinite(out["price"].to_numpy())
        if has_price.any():
            i = int(np.flatnonzero(has_price)[0])
            raise PriceDataError(
                f"{source}: row {rows[i]}: {dates.iloc[i].date()} has {dl[i]} hours but HE{hours[i]} holds a price "
                f"({out['price'].iloc[i]}); that hour does not exist"
            )
        out = out[~past_end]
    cols = ["time", "region", "price", "energy", "congestion", "loss", "trade_date", "trade_hour", "row"]
    return out[cols].reset_index(drop=True)


def read_caiso_workbook(path: str | Path, *, tz: str = DEFAULT_TZ,
                        cache_dir: Path | None | bool = None) -> pd.DataFrame:
    """All regions of a CAISO Load Settlement Price Report (``.xlsx``, or a ``.csv`` of the same columns).

    See :func:`parse_workbook_frame` for the columns. ``cache_dir=False`` disables the cache.
    """
    path = _check_file(Path(path))
    if path.suffix.lower() == ".csv":
        try:
            raw = pd.read_csv(path, dtype=str, keep_default_na=False, na_values=[""])
        except Exception as exc:
            raise PriceDataError(f"{path}: cannot read as CSV: {exc}") from exc
        return parse_workbook_frame(raw, source=str(path), tz=tz, row_offset=2)
    return _parsed_workbook(str(path), _sha256(path), tz, _cache_key(cache_dir))


def _cache_key(cache_dir: Path | None | bool) -> str:
    if cache_dir is False:
        return ""
    return str(cache_dir if isinstance(cache_dir, (str, Path)) else cache_dir_default())


def _parsed_workbook(path_str: str, sha: str, tz: str, cache_dir_str: str) -> pd.DataFrame:
    raw = _raw_workbook_cached(path_str, sha, cache_dir_str)
    return parse_workbook_frame(raw, source=path_str, tz=tz)


def list_regions(path: str | Path, **kw) -> list[str]:
    """The regions (LAPs / nodes) in a workbook or OASIS file, sorted."""
    path = Path(path)
    if _is_oasis(path):
        df = _read_oasis_frame(path)
        col = "NODE" if "NODE" in df.columns else "NODE_ID"
        return sorted(df[col].dropna().astype(str).unique().tolist()) if col in df.columns else []
    return sorted(read_caiso_workbook(path, **kw)["region"].unique().tolist())


def _unknown_region(path: Path, region: str, available: list[str]) -> PriceDataError:
    return PriceDataError(f"{path}: prices.region = {region!r} is not in the file; available: {', '.join(available)}")


def series_from_frame(df: pd.DataFrame, region: str, *, source: str, fill_gaps_max_h: int = 0) -> pd.Series:
    """One region of a tidy frame (:func:`parse_workbook_frame`) as a checked hourly series."""
    available = sorted(df["region"].unique().tolist())
    if region not in available:
        raise PriceDataError(f"{source}: prices.region = {region!r} is not in the file; "
                             f"available: {', '.join(available)}")
    d = df[df["region"] == region]
    if fill_gaps_max_h > 0:  # a blank price is a missing hour, which the gap repair may fill
        d = d[np.isfinite(d["price"].to_numpy())]
    labels = [f"row {r} ({pd.Timestamp(t).date()} HE{h})"
              for r, t, h in zip(d["row"], d["trade_date"], d["trade_hour"])]
    return finalize_hourly(
        d["price"].to_numpy(), pd.DatetimeIndex(d["time"]), source=f"{source} [{region}]",
        labels=labels, fill_gaps_max_h=fill_gaps_max_h, name=region,
    )


# ----------------------------------------------------------------------------- OASIS
def _is_oasis(path: Path) -> bool:
    if path.suffix.lower() == ".zip":
        return True
    if path.suffix.lower() != ".csv":
        return False
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        head = f.readline()
    return "INTERVALSTARTTIME_GMT" in head or "LMP_TYPE" in head


def _read_oasis_frame(path: Path) -> pd.DataFrame:
    path = _check_file(path)
    try:
        if path.suffix.lower() == ".zip":
            return read_oasis_zip_bytes(path.read_bytes(), source=str(path))
        return pd.read_csv(path, dtype=str, keep_default_na=False, na_values=[""])
    except PriceDataError:
        raise
    except Exception as exc:
        raise PriceDataError(f"{path}: cannot read as an OASIS CSV: {exc}") from exc


def read_oasis_zip_bytes(data: bytes, *, source: str) -> pd.DataFrame:
    """The CSV inside an OASIS SingleZip response, as a string frame.

    OASIS answers errors with a zip holding an XML file (``INVALID_REQUEST.xml``);
    its ``ERR_DESC`` is put into the :class:`PriceDataError`.
    """
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile as exc:
        snippet = data[:200].decode("utf-8", errors="replace")
        raise PriceDataError(f"{source}: response is not a zip file: {snippet!r}") from exc
    names = zf.namelist()
    csvs = [n for n in names if n.lower().endswith(".csv")]
    if not csvs:
        xml = [n for n in names if n.lower().endswith(".xml")]
        detail = ""
        if xml:
            text = zf.read(xml[0]).decode("utf-8", errors="replace")
            m = re.search(r"<(?:\w+:)?ERR_DESC>(.*?)</", text, re.S)
            code = re.search(r"<(?:\w+:)?ERR_CODE>(.*?)</", text, re.S)
            detail = (f": OASIS error {code.group(1).strip() if code else '?'}: "
                      f"{m.group(1).strip() if m else text[:300]}")
        raise PriceDataError(f"{source}: zip holds no CSV (files: {names}){detail}")
    frames = [pd.read_csv(zf.open(n), dtype=str, keep_default_na=False, na_values=[""]) for n in sorted(csvs)]
    return pd.concat(frames, ignore_index=True)


def parse_oasis_frame(df: pd.DataFrame, *, source: str, node: str | None = None, tz: str = DEFAULT_TZ,
                      fill_gaps_max_h: int = 0) -> pd.Series:
    """An OASIS LMP export (string frame) as an hourly $/MWh series of its LMP rows.

    Keeps ``LMP_TYPE == "LMP"`` (or ``XML_DATA_ITEM == "LMP_PRC"``); the price is
    column ``MW`` (PRC_LMP, PRC_HASP_LMP) or ``VALUE`` (PRC_INTVL_LMP, PRC_RTPD_LMP).
    Sub-hourly intervals are averaged to the hour they start in. With several
    nodes in the file, ``node`` picks one (an unknown one lists those available).
    """
    cols = set(df.columns)
    price_col = next((c for c in OASIS_PRICE_COLUMNS if c in cols), None)
    need = ["INTERVALSTARTTIME_GMT"]
    missing = [c for c in need if c not in cols]
    if ("LMP_TYPE" not in cols and "XML_DATA_ITEM" not in cols):
        missing.append("LMP_TYPE")
    if price_col is None:
        missing.append("MW (or VALUE)")
    if missing:
        raise PriceDataError(f"{source}: missing column(s) {missing}; found {sorted(cols)}")
    lines = np.arange(len(df)) + 2  # CSV line numbers (header is line 1)
    if "LMP_TYPE" in cols:
        keep = df["LMP_TYPE"].astype(str).str.strip().str.upper().eq("LMP").to_numpy()
    else:
        keep = df["XML_DATA_ITEM"].astype(str).str.strip().str.upper().eq("LMP_PRC").to_numpy()
    d = df[keep]
    lines = lines[keep]
    if len(d) == 0:
        raise PriceDataError(f"{source}: no rows with LMP_TYPE == 'LMP'")
    node_col = "NODE" if "NODE" in cols else ("NODE_ID" if "NODE_ID" in cols else None)
    label = node or "LMP"
    if node_col is not None:
        nodes = sorted(d[node_col].dropna().astype(str).unique().tolist())
        if node is not None:
            if node not in nodes:
                raise PriceDataError(f"{source}: node {node!r} not in the file; available: {', '.join(nodes)}")
            sel = d[node_col].astype(str).eq(node).to_numpy()
            d, lines = d[sel], lines[sel]
        elif len(nodes) > 1:
            raise PriceDataError(f"{source}: the file holds several nodes, pick one; available: {', '.join(nodes)}")
        elif nodes:
            label = nodes[0]
    t = pd.to_datetime(d["INTERVALSTARTTIME_GMT"], utc=True, errors="coerce", format="ISO8601")
    bad = np.flatnonzero(t.isna().to_numpy())
    if len(bad):
        i = int(bad[0])
        raise PriceDataError(
            f"{source}: line {lines[i]}: INTERVALSTARTTIME_GMT {d['INTERVALSTARTTIME_GMT'].iloc[i]!r} is not a time"
        )
    raw_p = d[price_col]
    p = pd.to_numeric(raw_p, errors="coerce")
    bad = np.flatnonzero(p.isna().to_numpy())
    if len(bad):
        i = int(bad[0])
        raise PriceDataError(
            f"{source}: line {lines[i]} ({t.iloc[i]}): {price_col} {raw_p.iloc[i]!r} is not a number"
        )
    times = pd.DatetimeIndex(t).tz_convert(tz)
    hour = times.floor("h")
    sub_hourly = bool((times != hour).any())
    if sub_hourly:
        # several intervals per hour: duplicated intervals are still an error
        dup = pd.Index(times).duplicated()
        if dup.any():
            i = int(np.flatnonzero(dup)[0])
            raise PriceDataError(f"{source}: line {lines[i]}: duplicated interval starting {times[i]}")
        hk = hour.as_unit("ns").asi8
        g = pd.Series(p.to_numpy(dtype=np.float64)).groupby(hk).mean()
        first_line = pd.Series(lines).groupby(hk).first()
        idx = pd.DatetimeIndex(pd.to_datetime(g.index.to_numpy(), utc=True, unit="ns")).tz_convert(tz)
        return finalize_hourly(g.to_numpy(), idx, source=f"{source} [{label}]",
                               labels=[f"line {n}" for n in first_line.to_numpy()],
                               fill_gaps_max_h=fill_gaps_max_h, name=label)
    return finalize_hourly(p.to_numpy(dtype=np.float64), hour, source=f"{source} [{label}]",
                           labels=[f"line {n}" for n in lines], fill_gaps_max_h=fill_gaps_max_h, name=label)


def read_oasis_lmp_csv(path: str | Path, *, node: str | None = None, tz: str = DEFAULT_TZ,
                       fill_gaps_max_h: int = 0) -> pd.Series:
    """An OASIS LMP export (``.csv``, or the ``.zip`` OASIS returns) as an hourly $/MWh series."""
    path = Path(path)
    return parse_oasis_frame(_read_oasis_frame(path), source=str(path), node=node, tz=tz,
                             fill_gaps_max_h=fill_gaps_max_h)


def load_caiso_series(path: str | Path, region: str = "DLAP_PGAE-APND", *, tz: str = DEFAULT_TZ,
                      fill_gaps_max_h: int = 0, cache_dir: Path | None | bool = None) -> pd.Series:
    """One region of any CAISO price file, by suffix/content: workbook ``.xlsx`` (or its ``.csv``),
    OASIS LMP ``.csv`` / ``.zip``, or a plain series CSV (``time,price_usd_per_mwh``, as written by
    ``fedcharge prices fetch --out``; ``region`` is then only a label). An unknown region raises
    :class:`PriceDataError` listing those available.
    """
    path = _check_file(Path(path))
    if _is_oasis(path):
        df = _read_oasis_frame(path)
        node: str | None = region
        node_col = "NODE" if "NODE" in df.columns else ("NODE_ID" if "NODE_ID" in df.columns else None)
        if node_col is not None and region:
            nodes = df[node_col].dropna().astype(str).unique().tolist()
            if region not in nodes:
                raise _unknown_region(path, region, sorted(nodes))
        else:
            node = None
        return parse_oasis_frame(df, source=str(path), node=node, tz=tz, fill_gaps_max_h=fill_gaps_max_h)
    if path.suffix.lower() not in (".xlsx", ".xlsm", ".xls", ".csv"):
        raise PriceDataError(f"{path}: unknown price file type {path.suffix!r} (expected .xlsx, .csv or .zip)")
    if path.suffix.lower() == ".csv" and _is_series_csv(path):
        return read_series_csv(path, tz=tz, fill_gaps_max_h=fill_gaps_max_h, name=region)
    df = read_caiso_workbook(path, tz=tz, cache_dir=cache_dir)
    return series_from_frame(df, region, source=str(path), fill_gaps_max_h=fill_gaps_max_h)


# ----------------------------------------------------------------------------- plain series CSV
SERIES_PRICE_COLUMNS = ("price_usd_per_mwh", "price")
#: the end of an ISO-8601 time that carries its UTC offset: Z, +HH, +HHMM or +HH:MM
_OFFSET = r"(?:[zZ]|[+-]\d\d(?::?\d\d)?)$"


def _is_series_csv(path: Path) -> bool:
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        head = [c.strip() for c in f.readline().strip().split(",")]
    return "time" in head  # a series CSV (read_series_csv names a missing price column); a workbook has none


def read_series_csv(path: str | Path, *, tz: str = DEFAULT_TZ, fill_gaps_max_h: int = 0, name: str = "") -> pd.Series:
    """A plain hourly CSV: ``time`` (ISO-8601 with UTC offset) and ``price_usd_per_mwh`` (or ``price``).

    A time without an offset (``2017-01-01 00:00``) is refused, never read in a guessed zone (UTC
    would put every price 8 h off in California; local times are ambiguous at the DST fall-back
    hour): write the offset (``2017-01-01T00:00:00-08:00``) or ``Z``.
    """
    path = _check_file(Path(path))
    df = pd.read_csv(path, dtype=str, keep_default_na=False, na_values=[""])
    col = next((c for c in SERIES_PRICE_COLUMNS if c in df.columns), None)
    if "time" not in df.columns or col is None:
        raise PriceDataError(f"{path}: missing column(s); need 'time' and 'price_usd_per_mwh', "
                             f"found {list(df.columns)}")
    lines = np.arange(len(df)) + 2
    naive = np.flatnonzero(~df["time"].fillna("").str.strip().str.contains(_OFFSET).to_numpy())
    if len(naive):
        i = int(naive[0])
        raise PriceDataError(
            f"{path}: line {lines[i]}: time {df['time'].iloc[i]!r} has no UTC offset; the zone is not guessed: "
            "write it with its offset (2017-01-01T00:00:00-08:00) or Z"
        )
    t = pd.to_datetime(df["time"], utc=True, errors="coerce", format="ISO8601")
    bad = np.flatnonzero(t.isna().to_numpy())
    if len(bad):
        i = int(bad[0])
        raise PriceDataError(f"{path}: line {lines[i]}: time {df['time'].iloc[i]!r} is not a time with offset")
    back = np.flatnonzero(np.diff(pd.DatetimeIndex(t).asi8) < 0)
    if len(back):  # a series CSV is written in time order: rows out of order are a damaged file
        i = int(back[0]) + 1
        raise PriceDataError(f"{path}: line {lines[i]}: time {df['time'].iloc[i]!r} is before the line above "
                             f"({df['time'].iloc[i - 1]!r}): the rows must be in time order")
    p = pd.to_numeric(df[col], errors="coerce")
    bad = np.flatnonzero(p.isna().to_numpy() & df[col].notna().to_numpy())
    if len(bad):
        i = int(bad[0])
        raise PriceDataError(f"{path}: line {lines[i]}: {col} {df[col].iloc[i]!r} is not a number")
    keep = p.notna().to_numpy() if fill_gaps_max_h > 0 else np.ones(len(p), bool)
    return finalize_hourly(p.to_numpy(dtype=np.float64)[keep], pd.DatetimeIndex(t).tz_convert(tz)[keep],
                           source=str(path), labels=[f"line {n}" for n in lines[keep]],
                           fill_gaps_max_h=fill_gaps_max_h,
                           name=name or path.stem)
