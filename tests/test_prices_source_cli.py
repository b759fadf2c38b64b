"""load_prices(cfg) and the ``fedcharge prices`` commands."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from fedcharge.cli import app
from fedcharge.config import PricesConfig
from fedcharge.prices import PriceData, PriceDataError, PriceModel, default_price_model, load_prices

TZ = "America/Los_Angeles"
runner = CliRunner()


def test_load_prices_model_default_is_seeded():
    cfg = PricesConfig()  # source "model", 170 days from 2017-01-01, seed 2017
    d = load_prices(cfg)
    assert isinstance(d, PriceData)
    assert len(d.series) == 170 * 24 - 1  # the DST day has 23 hours
    assert len(d.days("train")) == 119 and len(d.days("eval")) == 51
    assert int(d.is_train.sum()) == 2855 and int((~d.is_train).sum()) == 1224
    again = load_prices(PricesConfig())  # same values -> a new object with the same series
    assert again is not d
    pd.testing.assert_series_equal(again.series, d.series)
    other = load_prices(PricesConfig(model_seed=1))
    assert other is not d and not np.allclose(other.prices_usd_per_mwh, d.prices_usd_per_mwh)
    expected = default_price_model().generate("2017-01-01", 170, 2017, TZ)
    pd.testing.assert_series_equal(d.series, expected)


def test_load_prices_model_params_file(tmp_path):
    m = default_price_model().model_copy(update={"spike_start_prob": [0.0] * 24, "label": "nospike"})
    p = tmp_path / "p.json"
    m.to_json(p)
    d = load_prices(PricesConfig(model_params=p, model_days=30, model_start="2018-06-01"))
    assert d.series.index[0] == pd.Timestamp("2018-06-01", tz=TZ) and len(d.series) == 720
    assert d.series.max() < 200  # no spikes in this parameter set
    assert d.region.startswith("model:nospike")


def test_load_prices_caiso(caiso_xlsx):
    d = load_prices(PricesConfig(source="caiso", path=caiso_xlsx, region="DLAP_SCE-APND"))
    assert d.region == "DLAP_SCE-APND" and len(d.series) == 4079
    assert d.series.mean() == pytest.approx(26.62, abs=0.005)
    again = load_prices(PricesConfig(source="caiso", path=caiso_xlsx, region="DLAP_SCE-APND"))  # from the cache folder
    pd.testing.assert_series_equal(again.series, d.series)
    with pytest.raises(PriceDataError,
                       match="prices.region = 'DLAP_XYZ' is not in the file; available: DLAP_PGAE-APND"):
        load_prices(PricesConfig(source="caiso", path=caiso_xlsx, region="DLAP_XYZ"))


def test_cli_show_real_file(caiso_xlsx):
    r = runner.invoke(app, ["prices", "show", str(caiso_xlsx)])
    assert r.exit_code == 0, r.output
    out = " ".join(r.output.split())
    assert "4079 hours" in out
    assert "│ train │ 119 │ 2855 │" in out and "│ eval │ 51 │ 1224 │" in out
    assert "2017-03-12" in out


def test_cli_fit_writes_loadable_params(caiso_xlsx, tmp_path):
    out = tmp_path / "fit.json"
    r = runner.invoke(app, ["prices", "fit", str(caiso_xlsx), "--region", "DLAP_PGAE-APND", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "lag-1 autocorr" in r.output and "0.426" in r.output and "share < 0" in r.output
    m = PriceModel.from_json(out)
    np.testing.assert_allclose(m.ar_coefs, default_price_model().ar_coefs, atol=1e-9)


@pytest.mark.parametrize(
    "args, message",
    [
        (["prices", "show", "/nonexistent/prices.xlsx"], "no such file"),
        (["prices", "fit", "{bad}"], "missing column"),
        (["prices", "show", "{bad}", "--region", "A"], "missing column"),
    ],
)
def test_cli_bad_input_exits_2_without_traceback(tmp_path, args, message):
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    args = [a.replace("{bad}", str(bad)) for a in args]
    r = runner.invoke(app, args)
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output
    assert r.exception is None or isinstance(r.exception, SystemExit)


def test_cli_unknown_region(caiso_xlsx):
    r = runner.invoke(app, ["prices", "show", str(caiso_xlsx), "--region", "NOPE"])
    assert r.exit_code == 2
    assert "available: DLAP_PGAE-APND" in " ".join(r.output.split())
