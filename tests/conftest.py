"""Shared fixtures. The real CAISO file is read from ../shared/data (or $FEDCHARGE_CAISO_XLSX)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def pytest_configure(config: pytest.Config) -> None:
    """The suite's JAX compilation cache (``sac.compile_cache: user`` resolves under $XDG_CACHE_HOME):
    one folder for the whole run, shared by its training subprocesses, never the user's own."""
    if "FEDCHARGE_TEST_CACHE_HOME" not in os.environ:
        import tempfile

        os.environ["FEDCHARGE_TEST_CACHE_HOME"] = _made_cache[0] = tempfile.mkdtemp(prefix="fedcharge-test-cache-")
    os.environ["XDG_CACHE_HOME"] = os.environ["FEDCHARGE_TEST_CACHE_HOME"]


_made_cache: list[str] = [""]


def pytest_unconfigure(config: pytest.Config) -> None:
    if _made_cache[0]:
        import shutil

        shutil.rmtree(_made_cache[0], ignore_errors=True)


_CAISO_NAME = "CAISO_LoadSettlementPriceReport_2017_Jan01-Jun19.xlsx"


def _find_caiso() -> Path | None:
    env = os.environ.get("FEDCHARGE_CAISO_XLSX")
    candidates = [Path(env)] if env else []
    candidates += [REPO.parent / "shared" / "data" / _CAISO_NAME, REPO.parent.parent / "shared" / "data" / _CAISO_NAME]
    for c in candidates:
        if c.is_file():
            return c
    return None


def shared_data_file(name: str) -> Path:
    """Path of ``name`` in ../shared/data; skips (fails under CI) where it is absent."""
    for c in (REPO.parent / "shared" / "data" / name, REPO.parent.parent / "shared" / "data" / name):
        if c.is_file():
            return c
    msg = f"real data file {name} not found in ../shared/data"
    if os.environ.get("FEDCHARGE_REQUIRE_DATA") == "1":
        pytest.fail(msg + " (FEDCHARGE_REQUIRE_DATA=1)")
    pytest.skip(msg)


@pytest.fixture(scope="session")
def demand_forecast_csv() -> Path:
    """The real EIA-930 CAISO demand and day-ahead demand forecast file (2015-07 .. 2019-07, UTC)."""
    return shared_data_file("EIA930_CISO_hourly_demand_and_DA_forecast_2015-2019_UTC.csv")


@pytest.fixture(scope="session")
def day_ahead_price_proxy_csv() -> Path:
    """The real 2017 day-ahead price proxy (StorageVET layout, node not stated)."""
    return shared_data_file("StorageVET_hourly_timeseries_2017_DA_price_proxy.csv")


@pytest.fixture(scope="session")
def caiso_xlsx() -> Path:
    """Path of the real CAISO 2017 workbook; skips (fails under CI) where it is absent."""
    path = _find_caiso()
    if path is None:
        msg = f"real CAISO file {_CAISO_NAME} not found in ../shared/data or $FEDCHARGE_CAISO_XLSX"
        if os.environ.get("FEDCHARGE_REQUIRE_DATA") == "1":
            pytest.fail(msg + " (FEDCHARGE_REQUIRE_DATA=1)")
        pytest.skip(msg)
    return path


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A completed 2-round federated run of ``helpers.tiny_cfg(eval_every=0)``, trained once a session:
    copy it (``shutil.copytree``) before changing it."""
    from fedcharge.launch.training import train
    from helpers import tiny_cfg

    out = tmp_path_factory.mktemp("tiny_run") / "run"
    train(tiny_cfg(num_rounds=2, eval_every=0), out, progress=False)
    return out
