"""The stage runner on the real viewpoints and fetch stages against a local tile server."""

from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.base.errors import PipelineError, StageError
from pipeline.jobs.runner import Pipeline
from pipeline.recipe import Recipe, load_recipe
from pipeline.recipe.region import RegionTable
from pipeline.stages.fetch import FetchStage
from pipeline.stages.viewpoints import ViewpointsStage, viewpoint_grid
from pipeline.tiles.tilemath import TILE_SIZE_PX, snapshot_window
from tests.flaky_server import FlakyTileServer, solid_tile_png


def url_recipe(tmp_path: Path, url: str, stride_m: float = 40.0) -> Recipe:
    """A 2 x 3 grid of 40 m snapshots in central Helsinki, tiles from ``url``."""
    path = tmp_path / "tiny.toml"
    path.write_text(
        textwrap.dedent(
            f"""
            name = "tiny"
            [region]
            west = 24.9400
            south = 60.1680
            east = 24.9422
            north = 60.16872
            [tiles]
            source = "{url}"
            retries = 2
            backoff_s = 0.01
            read_timeout_s = 1.0
            [snapshot]
            size_m = 40.0
            stride_m = {stride_m}
            """
        )
    )
    return load_recipe(path)


def fetch_stages() -> list:
    """The first two stages: the flaky server's synthetic tiles are not a map to classify."""
    return [ViewpointsStage(), FetchStage()]


def snapshot_files(city_dir: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((city_dir / "fetch").iterdir())}


def test_fetch_writes_exact_crops_and_a_rerun_does_nothing(tmp_path: Path, server: FlakyTileServer) -> None:
    recipe = url_recipe(tmp_path, server.url_template)
    pipeline = Pipeline(recipe, fetch_stages(), tmp_path / "data")
    viewpoints, fetch = pipeline.run(jobs=2, progress=False)
    assert (viewpoints.completed, fetch.completed, fetch.failed) == (1, 6, [])

    grid = json.loads((pipeline.city_dir / "viewpoints" / "viewpoints.json").read_text())["viewpoints"]
    assert [v["id"] for v in grid] == [f"r000{r}c000{c}" for r in range(2) for c in range(3)]
    first = grid[0]
    sidecar = json.loads((pipeline.city_dir / "fetch" / "r0000c0000.json").read_text())
    window = snapshot_window(first["lat"], first["lon"], 40.0, 20)
    assert sidecar["size_px"] == [window.size_px] * 2 and sidecar["zoom"] == 20
    assert abs(sidecar["ground_size_m"] - 40.0) < 0.1
    assert len(sidecar["tiles"]) == len(window.tiles())

    # The snapshot's corner pixel is the pixel of the tile under it (solid tiles encode their x and y).
    image = cv2.imread(str(pipeline.city_dir / "fetch" / "r0000c0000.png"))
    tx, ty = window.x0 // TILE_SIZE_PX, window.y0 // TILE_SIZE_PX
    tile = cv2.imdecode(np.frombuffer(solid_tile_png(20, tx, ty), np.uint8), cv2.IMREAD_COLOR)
    assert (image[0, 0] == tile[window.y0 % 256, window.x0 % 256]).all()

    before = snapshot_files(pipeline.city_dir)
    requests = sum(server.requests.values())
    viewpoints, fetch = pipeline.run(jobs=2, progress=False)
    assert (viewpoints.skipped, fetch.skipped, fetch.completed) == (1, 6, 0)
    assert sum(server.requests.values()) == requests
    assert snapshot_files(pipeline.city_dir) == before


def test_failures_are_recorded_with_the_reason_and_retried_next_run(
    tmp_path: Path, server: FlakyTileServer
) -> None:
    recipe = url_recipe(tmp_path, server.url_template)
    first = viewpoint_grid(recipe.bbox(), 40.0, 40.0)[0]
    bad = snapshot_window(first.lat, first.lon, 40.0, 20).tiles()[0]
    server.script[f"/20/{bad.x}/{bad.y}.png"] = ["503"] * 3  # more than the 2 retries allow
    pipeline = Pipeline(recipe, fetch_stages(), tmp_path / "data")
    _, fetch = pipeline.run(jobs=1, progress=False)
    assert fetch.completed == 5 and [f.item for f in fetch.failed] == ["r0000c0000"]
    assert "HTTP 503" in fetch.failed[0].reason and f"/20/{bad.x}/{bad.y}.png" in fetch.failed[0].reason
    assert not (pipeline.city_dir / "fetch" / "r0000c0000.png").exists()
    assert not list(pipeline.city_dir.rglob("*.partial"))
    status = {s.stage: s for s in pipeline.status()}
    assert (status["fetch"].done, len(status["fetch"].failed), status["fetch"].pending) == (5, 1, 0)

    _, fetch = pipeline.run(jobs=1, progress=False)  # the server has recovered
    assert (fetch.completed, fetch.skipped, fetch.failed) == (1, 5, [])


def test_changed_settings_redo_the_stage_and_those_after_it(tmp_path: Path, server: FlakyTileServer) -> None:
    data = tmp_path / "data"
    Pipeline(url_recipe(tmp_path, server.url_template), fetch_stages(), data).run(jobs=1, progress=False)
    requests = sum(server.requests.values())
    denser = url_recipe(tmp_path, server.url_template, stride_m=20.0)
    viewpoints, fetch = Pipeline(denser, fetch_stages(), data).run(jobs=1, progress=False)
    n_viewpoints = len(viewpoint_grid(denser.region, 40.0, 20.0))
    assert n_viewpoints > 6
    assert (viewpoints.completed, fetch.completed, fetch.skipped) == (1, n_viewpoints, 0)
    # The new snapshots are stitched from the tile cache: nothing is fetched twice.
    assert sum(server.requests.values()) - requests < requests


def test_force_redoes_a_stage_and_its_downstream(tmp_path: Path, server: FlakyTileServer) -> None:
    pipeline = Pipeline(url_recipe(tmp_path, server.url_template), fetch_stages(), tmp_path / "data")
    pipeline.run(jobs=1, progress=False)
    before = snapshot_files(pipeline.city_dir)
    viewpoints, fetch = pipeline.run(force=["viewpoints"], jobs=1, progress=False)
    assert (viewpoints.completed, fetch.completed) == (1, 6)
    assert snapshot_files(pipeline.city_dir) == before  # same inputs, byte-identical outputs
    (fetch,) = pipeline.run(stages=["fetch"], jobs=1, progress=False)
    assert fetch.skipped == 6


def test_a_deleted_output_is_redone(tmp_path: Path, server: FlakyTileServer) -> None:
    pipeline = Pipeline(url_recipe(tmp_path, server.url_template), fetch_stages(), tmp_path / "data")
    pipeline.run(jobs=1, progress=False)
    (pipeline.city_dir / "fetch" / "r0001c0002.png").unlink()
    _, fetch = pipeline.run(jobs=1, progress=False)
    assert (fetch.completed, fetch.skipped) == (1, 5)


def test_stage_order_and_names_are_checked(tmp_path: Path, server: FlakyTileServer) -> None:
    pipeline = Pipeline(url_recipe(tmp_path, server.url_template), fetch_stages(), tmp_path / "data")
    with pytest.raises(StageError, match="run 'viewpoints' first"):
        pipeline.run(stages=["fetch"], progress=False)
    with pytest.raises(StageError, match="unknown stage"):
        pipeline.run(stages=["fetchh"], progress=False)
    assert {s.stage: s.total for s in pipeline.status()} == {"viewpoints": 1, "fetch": None}


def test_one_run_per_city_at_a_time(tmp_path: Path, server: FlakyTileServer) -> None:
    pipeline = Pipeline(url_recipe(tmp_path, server.url_template), fetch_stages(), tmp_path / "data")
    with pipeline._lock(), pytest.raises(PipelineError, match=r"another run \(pid \d+\) is already working"):
        pipeline.run(progress=False)


def test_a_dead_workers_temporary_in_the_tile_cache_is_swept(tmp_path: Path, server: FlakyTileServer) -> None:
    """A worker killed while writing a tile leaves ``.<tile>.png.<hex>.partial`` in the city's cache, outside
    every stage folder; the next run removes it and keeps the cached tiles."""
    recipe = url_recipe(tmp_path, server.url_template)
    pipeline = Pipeline(recipe, fetch_stages(), tmp_path / "data")
    pipeline.run(jobs=1, progress=False)
    tiles = sorted((pipeline.city_dir / "cache" / "tiles").rglob("*.png"))
    left = tiles[0].with_name(f".{tiles[0].name}.0123abcd.partial")
    left.write_bytes(b"half a tile")
    pipeline.run(jobs=1, progress=False)
    assert not left.exists() and sorted((pipeline.city_dir / "cache" / "tiles").rglob("*.png")) == tiles


@given(
    lat=st.floats(0.0, 70.0),
    lon=st.floats(-170.0, 170.0),
    width_km=st.sampled_from([0.2, 0.4, 0.41, 0.6, 0.8, 1.0, 1.42, 2.0, 3.02]),
    height_km=st.sampled_from([0.2, 0.4, 0.6, 0.62, 1.0, 2.0]),
)
@settings(max_examples=200, deadline=None)
def test_a_region_of_w_by_h_km_gives_floor_w_over_s_by_floor_h_over_s_viewpoints(
    lat: float, lon: float, width_km: float, height_km: float
) -> None:
    """The centre/size form at stride = size = 200 m, anywhere from the equator to 70°: every row is full,
    north of the centre too (0.4 km × 0.4 km gave 3 maps, 0.6 × 0.6 gave 7), and rows are 200 m apart."""
    region = RegionTable(center_lat=lat, center_lon=lon, width_km=width_km, height_km=height_km).region()
    grid = viewpoint_grid(region, 200.0, 200.0)
    columns, rows = math.floor(width_km / 0.2 + 1e-9), math.floor(height_km / 0.2 + 1e-9)
    assert len(grid) == columns * rows
    assert {(v.row, v.col) for v in grid} == {(r, c) for r in range(rows) for c in range(columns)}
    narrowing_m = width_km * 1000 * math.tan(math.radians(lat + 0.01)) * height_km * 500 / 6378137.0
    for v in grid:  # each snapshot inside the box, up to its narrowing north of the centre
        east_m = (region.east - v.lon) * math.radians(1) * 6378137.0 * math.cos(math.radians(v.lat))
        assert east_m >= 100.0 - narrowing_m - 0.002  # centres are rounded to 1e-8 degrees, ~1 mm
