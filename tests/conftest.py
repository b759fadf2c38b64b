"""Shared fixtures. The real CAISO file is read from ../shared/data (or $FEDCHARGE_CAISO_XLSX)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
_CAISO_NAME = "CAISO_LoadSettlementPriceReport_2017_Jan01-Jun19.xlsx"


def _find_caiso() -> Path | None:
    env = os.environ.get("FEDCHARGE_CAISO_XLSX")
    candidates = [Path(env)] if env else []
    candidates += [REPO.parent / "shared" / "data" / _CAISO_NAME, REPO.parent.parent / "shared" / "data" / _CAISO_NAME]
    for c in candidates:
        if c.is_file():
            return c
    return None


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
