"""`fedcharge plot trips`: paper Fig. 3 as a PNG."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from fedcharge.config import Config, UsersConfig, default_user_types
from fedcharge.plots.trips import plot_trip_distributions
from helpers import paper_config

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, "not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def test_plot_writes_png_of_expected_size(tmp_path):
    out = plot_trip_distributions(paper_config(), tmp_path / "sub" / "trips.png", samples=2_000)
    assert out == tmp_path / "sub" / "trips.png"
    assert png_size(out) == (1300, 700)
    assert out.stat().st_size > 30_000  # six panels with curves and histograms, not a blank canvas


def test_plot_without_samples_and_with_custom_types(tmp_path):
    types = default_user_types()
    extra = types[0].model_copy(update={"name": "night-shift"})
    cfg = Config(users=UsersConfig(types=types + [extra]))
    out = plot_trip_distributions(cfg, tmp_path / "t.png", samples=0)
    assert png_size(out) == (1300, 700)


def test_cli_plot_trips(tmp_path):
    typer_testing = pytest.importorskip("typer.testing")
    from fedcharge.cli import app

    out = tmp_path / "fig3.png"
    res = typer_testing.CliRunner().invoke(app, ["plot", "trips", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "wrote" in res.output
    assert png_size(out) == (1300, 700)
