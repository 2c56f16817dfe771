"""The city-scale plan: exact counts from the recipe, costs from a finished run's ledger."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.jobs.runner import Pipeline
from pipeline.plan import count_tiles, measure, plan_text
from pipeline.recipe import load_recipe
from pipeline.stages import all_stages
from pipeline.stages.viewpoints import viewpoint_grid
from pipeline.tiles.tilemath import snapshot_window
from tests.conftest import kluuvi_recipe


def test_tiles_shared_by_neighbours_are_counted_once() -> None:
    recipe = load_recipe("helsinki")
    grid = viewpoint_grid(recipe.bbox(), recipe.snapshot.size_m, recipe.snapshot.stride_m)
    union = {t for v in grid for t in snapshot_window(v.lat, v.lon, recipe.snapshot.size_m, 20).tiles()}
    total = sum(len(snapshot_window(v.lat, v.lon, recipe.snapshot.size_m, 20).tiles()) for v in grid)
    assert count_tiles(recipe) == (len(grid), len(union))
    assert len(union) < total  # neighbouring snapshots do share edge tiles


def test_plan_uses_the_measured_costs(tmp_path: Path) -> None:
    pipeline = Pipeline(load_recipe(kluuvi_recipe(tmp_path)), all_stages(), tmp_path / "data")
    pipeline.run(jobs=1, progress=False)
    measured = measure(pipeline.city_dir)
    assert measured.maps_measured == 4 and measured.stages["classify"].seconds > 0
    assert measured.bytes_per_tile > 0 and measured.episodes_per_kept_map > 0
    text = plan_text(load_recipe("helsinki"), measured, [1, 4])
    assert "viewpoints (maps): 28" in text and "projected time on    4 worker(s)" in text


def test_plan_needs_a_finished_run(tmp_path: Path) -> None:
    with pytest.raises(Exception, match="no finished run"):
        measure(tmp_path / "nothing")
