"""fetch_oasis_lmp against a loopback HTTP server that answers like OASIS SingleZip."""

from __future__ import annotations

import io
import threading
import urllib.parse
import zipfile
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from fedcharge.cli import app as root_app
from fedcharge.prices import PriceDataError, load_caiso_series
from fedcharge.prices.fetch import fetch_oasis_lmp, oasis_url

TZ = "America/Los_Angeles"
NODE = "DLAP_PGAE-APND"
HEADER = ("INTERVALSTARTTIME_GMT,INTERVALENDTIME_GMT,OPR_DT,OPR_HR,OPR_INTERVAL,NODE_ID_XML,NODE_ID,NODE,"
          "MARKET_RUN_ID,LMP_TYPE,XML_DATA_ITEM,PNODE_RESMRID,GRP_TYPE,POS,{price},GROUP")
T_REF = pd.Timestamp("2017-01-01T08:00:00Z")


def true_price(t_utc: pd.Timestamp) -> float:
    """The price the fake OASIS serves for the interval starting at ``t_utc``."""
    return round((t_utc - T_REF) / pd.Timedelta(minutes=5) * 0.1, 4)


def build_csv(query: dict) -> str:
    q = query["queryname"]
    step = pd.Timedelta(hours=1) if q == "PRC_LMP" else pd.Timedelta(minutes=5)
    price_col = "MW" if q == "PRC_LMP" else "VALUE"
    t0 = pd.Timestamp(query["startdatetime"].replace("-0000", "Z"))
    t1 = pd.Timestamp(query["enddatetime"].replace("-0000", "Z"))
    node, run = query["node"], query["market_run_id"]
    lines = [HEADER.format(price=price_col)]
    for typ, item in (("MCC", "LMP_CONG_PRC"), ("LMP", "LMP_PRC"), ("MCE", "LMP_ENE_PRC")):
        t = t0
        while t < t1:
            loc = t.tz_convert(TZ)
            v = true_price(t) if typ == "LMP" else -999.0
            lines.append(f"{t:%Y-%m-%dT%H:%M:%S}-00:00,{t + step:%Y-%m-%dT%H:%M:%S}-00:00,{loc:%Y-%m-%d},"
                         f"{loc.hour + 1},1,{node},{node},{node},{run},{typ},{item},{node},ALL,1,{v},1")
            t += step
    return "\n".join(lines) + "\n"


class FakeOasis(BaseHTTPRequestHandler):
    requests: list[dict] = []

    def log_message(self, *args):  # quiet
        pass

    def do_GET(self):
        url = urllib.parse.urlparse(self.path)
        query = {k: v[0] for k, v in urllib.parse.parse_qs(url.query).items()}
        type(self).requests.append(query)
        if url.path != "/oasisapi/SingleZip":
            self.send_error(404, "Not Found")
            return
        if query.get("node") == "BROKEN":
            self.send_error(503, "Service Unavailable")
            return
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            if query.get("node") == "NODATA":
                zf.writestr("INVALID_REQUEST.xml",
                            "<m:OASISReport xmlns:m='x'><m:ERR_CODE>1000</m:ERR_CODE>"
                            "<m:ERR_DESC>No data returned for the specified selection</m:ERR_DESC></m:OASISReport>")
            else:
                name = f"{query['startdatetime'][:8]}_{query['enddatetime'][:8]}_{query['queryname']}_v1.csv"
                zf.writestr(name, build_csv(query))
        body = buf.getvalue()
        self.send_response(200)
        self.send_header("Content-Type", "application/x-zip-compressed")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)


@pytest.fixture(scope="module")
def oasis():
    server = ThreadingHTTPServer(("127.0.0.1", 0), FakeOasis)
    th = threading.Thread(target=server.serve_forever, daemon=True)
    th.start()
    yield f"http://127.0.0.1:{server.server_address[1]}/oasisapi/SingleZip"
    server.shutdown()
    server.server_close()


@pytest.fixture(autouse=True)
def _clear_requests():
    FakeOasis.requests.clear()


def test_url_has_the_oasis_parameters():
    from datetime import date

    url = oasis_url("https://oasis.caiso.com/oasisapi/SingleZip", "PRC_LMP", "DAM", NODE,
                    date(2017, 1, 1), date(2017, 2, 1))
    assert url == ("https://oasis.caiso.com/oasisapi/SingleZip?queryname=PRC_LMP&startdatetime=20170101T08:00-0000"
                   "&enddatetime=20170201T08:00-0000&version=1&market_run_id=DAM&node=DLAP_PGAE-APND&resultformat=6")


def test_fetch_dam_chunks_and_cache(oasis, tmp_path):
    s = fetch_oasis_lmp(NODE, "2017-01-01", "2017-03-15", market="DAM", cache_dir=tmp_path, base_url=oasis,
                        pause_s=0)
    # 31 + 31 + 12 days -> 3 requests, split at local midnights, in UTC
    assert [(q["startdatetime"], q["enddatetime"]) for q in FakeOasis.requests] == [
        ("20170101T08:00-0000", "20170201T08:00-0000"),
        ("20170201T08:00-0000", "20170304T08:00-0000"),
        ("20170304T08:00-0000", "20170316T07:00-0000"),  # after DST: local midnight is 07:00 UTC
    ]
    assert all(q["queryname"] == "PRC_LMP" and q["market_run_id"] == "DAM" and q["resultformat"] == "6"
               and q["version"] == "1" and q["node"] == NODE for q in FakeOasis.requests)
    assert len(s) == 74 * 24 - 1  # 2017-03-12 has 23 hours
    assert len(s["2017-03-12"]) == 23
    assert s.index[0] == pd.Timestamp("2017-01-01 00:00", tz=TZ)
    assert s.index[-1] == pd.Timestamp("2017-03-15 23:00", tz=TZ)
    expected = [true_price(t) for t in s.index.tz_convert("UTC")]
    assert s.to_numpy() == pytest.approx(expected)
    cached = sorted(p.name for p in (tmp_path / "oasis").iterdir())
    assert cached == [f"PRC_LMP_DAM_{NODE}_20170101_20170131.csv", f"PRC_LMP_DAM_{NODE}_20170201_20170303.csv",
                      f"PRC_LMP_DAM_{NODE}_20170304_20170315.csv"]
    # second call: served from the cache, no request at all (even with the server URL unreachable)
    FakeOasis.requests.clear()
    s2 = fetch_oasis_lmp(NODE, "2017-01-01", "2017-03-15", market="DAM", cache_dir=tmp_path,
                         base_url="http://127.0.0.1:9/unreachable", pause_s=0)
    assert FakeOasis.requests == []
    pd.testing.assert_series_equal(s, s2)


def test_fetch_rtm_averages_5min_to_hours(oasis, tmp_path):
    s = fetch_oasis_lmp(NODE, "2017-01-02", "2017-01-02", market="RTM", cache_dir=tmp_path, base_url=oasis, pause_s=0)
    assert FakeOasis.requests[0]["queryname"] == "PRC_INTVL_LMP"
    assert FakeOasis.requests[0]["market_run_id"] == "RTM"
    assert len(s) == 24
    t = pd.Timestamp("2017-01-02 00:00", tz=TZ).tz_convert("UTC")
    twelve = [true_price(t + pd.Timedelta(minutes=5 * k)) for k in range(12)]
    assert s.iloc[0] == pytest.approx(np.mean(twelve))
    assert s.iloc[1] - s.iloc[0] == pytest.approx(1.2)  # 12 intervals x 0.1 $/MWh


def test_fetch_http_error_is_clear(oasis, tmp_path):
    with pytest.raises(PriceDataError, match=r"OASIS request failed: HTTP 503 Service Unavailable for http://127\.0\.0\.1"):
        fetch_oasis_lmp("BROKEN", "2017-01-01", "2017-01-02", cache_dir=tmp_path, base_url=oasis, pause_s=0)
    with pytest.raises(PriceDataError, match="HTTP 404"):
        fetch_oasis_lmp(NODE, "2017-01-01", "2017-01-02", cache_dir=tmp_path, base_url=oasis + "/wrong", pause_s=0)
    with pytest.raises(PriceDataError, match="OASIS error 1000: No data returned"):
        fetch_oasis_lmp("NODATA", "2017-01-01", "2017-01-02", cache_dir=tmp_path, base_url=oasis, pause_s=0)
    assert not list((tmp_path / "oasis").glob("*.csv")) if (tmp_path / "oasis").exists() else True
    with pytest.raises(PriceDataError, match="cannot reach OASIS"):
        fetch_oasis_lmp(NODE, "2017-01-01", "2017-01-02", cache_dir=tmp_path, base_url="http://127.0.0.1:9/x",
                        pause_s=0, timeout=5)
    with pytest.raises(PriceDataError, match="end 2017-01-01 is before start 2017-01-05"):
        fetch_oasis_lmp(NODE, "2017-01-05", "2017-01-01", cache_dir=tmp_path, base_url=oasis)
    with pytest.raises(PriceDataError, match="market 'XYZ' unknown"):
        fetch_oasis_lmp(NODE, "2017-01-01", "2017-01-01", market="XYZ", cache_dir=tmp_path, base_url=oasis)


def test_cli_fetch_writes_a_readable_csv(oasis, tmp_path):
    out = tmp_path / "jan.csv"
    r = CliRunner().invoke(root_app, ["prices", "fetch", "--node", NODE, "--start", "2017-01-01", "--end",
                                      "2017-01-03", "--market", "DAM", "--cache-dir", str(tmp_path / "c"),
                                      "--base-url", oasis, "--out", str(out), "--pause-s", "0"])
    assert r.exit_code == 0, r.output
    assert "72 hours" in r.output
    s = load_caiso_series(out, NODE)
    assert len(s) == 72 and s.iloc[1] - s.iloc[0] == pytest.approx(1.2)
    r = CliRunner().invoke(root_app, ["prices", "fetch", "--node", "BROKEN", "--start", "2017-01-01", "--end",
                                      "2017-01-01", "--cache-dir", str(tmp_path / "c"), "--base-url", oasis,
                                      "--pause-s", "0"])
    assert r.exit_code == 2
    assert "HTTP 503" in r.output and "Traceback" not in r.output
