"""Tile math against mercantile, known tiles and the ground-scale formula of the design."""

from __future__ import annotations

import math

import mercantile
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pipeline.tiles.tilemath import (
    TILE_SIZE_PX,
    PixelWindow,
    global_pixel,
    ground_metres_per_pixel,
    metres_per_pixel_3857,
    snapshot_window,
)

lats = st.floats(-80, 80, allow_nan=False)
lons = st.floats(-179.9, 179.9, allow_nan=False)


@pytest.mark.parametrize(
    ("lat", "lon", "tile"),
    [
        # The tile that the real renderd + mod_tile stack served for central Helsinki (fixtures/carto).
        (60.169, 24.94, (596931, 303519)),
        (0.0, 0.0, (524288, 524288)),
    ],
)
def test_known_zoom20_tiles(lat: float, lon: float, tile: tuple[int, int]) -> None:
    px, py = global_pixel(lon, lat, 20)
    assert (int(px // TILE_SIZE_PX), int(py // TILE_SIZE_PX)) == tile
    assert tuple(mercantile.tile(lon, lat, 20))[:2] == tile


def test_ground_scale_matches_the_design() -> None:
    assert metres_per_pixel_3857(20) == pytest.approx(0.149291, abs=1e-6)
    assert ground_metres_per_pixel(0.0, 20) == pytest.approx(0.149, abs=1e-3)
    assert ground_metres_per_pixel(60.169, 20) == pytest.approx(0.0742638570702795, rel=1e-12)


@given(lats, lons, st.integers(1, 22))
def test_global_pixel_agrees_with_mercantile_tile(lat: float, lon: float, zoom: int) -> None:
    px, py = global_pixel(lon, lat, zoom)
    tile = mercantile.tile(lon, lat, zoom)
    eps = 1e-6  # mercantile and EPSG:3857 round differently exactly on a tile edge (a millionth of a tile)
    assert tile.x - eps <= px / TILE_SIZE_PX < tile.x + 1 + eps
    assert tile.y - eps <= py / TILE_SIZE_PX < tile.y + 1 + eps


@given(lats, lons, st.floats(20, 400))
def test_snapshot_window_is_centred_and_has_the_ground_size(lat: float, lon: float, size_m: float) -> None:
    window = snapshot_window(lat, lon, size_m, 20)
    ground = ground_metres_per_pixel(lat, 20)
    assert abs(window.size_px * ground - size_m) <= ground / 2 + 1e-9
    cx, cy = global_pixel(lon, lat, 20)
    assert abs(window.x0 + window.size_px / 2 - cx) <= 1
    assert abs(window.y0 + window.size_px / 2 - cy) <= 1


@given(lats, lons, st.floats(5, 150))
def test_window_tiles_are_exactly_the_tiles_mercantile_finds_for_its_bbox(
    lat: float, lon: float, size_m: float
) -> None:
    window = snapshot_window(lat, lon, size_m, 20)
    west, south, east, north = window.bbox_wgs84()
    # Shrink by a hair so that tiles merely touching an edge are not counted.
    eps = 1e-9
    expected = set(mercantile.tiles(west + eps, south + eps, east - eps, north - eps, 20))
    assert set(window.tiles()) == expected


def test_bbox_round_trips_through_mercantile() -> None:
    window = PixelWindow(20, 596931 * 256, 303519 * 256, 256)
    minx, miny, maxx, maxy = window.bbox_3857()
    bounds = mercantile.xy_bounds(596931, 303519, 20)
    assert (minx, miny, maxx, maxy) == pytest.approx(tuple(bounds), abs=1e-6)
    assert math.isclose(maxx - minx, 256 * metres_per_pixel_3857(20))
