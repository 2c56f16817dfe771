"""The city-scale plan: exact counts from the recipe, costs from a finished run's ledger."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.base.images import read_json
from pipeline.jobs.runner import Pipeline
from pipeline.recipe import load_recipe
from pipeline.stages import all_stages
from pipeline.stages.viewpoints import viewpoint_grid
from pipeline.tiles.tilemath import snapshot_window
from pipeline.tileserver.extracts import resolve_extract
from pipeline.tileserver.store import build_store
from pipeline.tools.plan import estimated_occupancy, footprint, make_plan, measure, plan_text
from tests.conftest import kluuvi_recipe


def test_tiles_shared_by_neighbours_are_counted_once() -> None:
    recipe = load_recipe("helsinki")
    grid = viewpoint_grid(recipe.bbox(), recipe.snapshot.size_m, recipe.snapshot.stride_m)
    union = {t for v in grid for t in snapshot_window(v.lat, v.lon, recipe.snapshot.size_m, 20).tiles()}
    total = sum(len(snapshot_window(v.lat, v.lon, recipe.snapshot.size_m, 20).tiles()) for v in grid)
    covered = footprint(recipe)
    assert (covered.maps, covered.tiles) == (len(grid), len(union))
    assert len(union) < total  # neighbouring snapshots do share edge tiles


def test_plan_uses_the_measured_costs_and_the_extracts_occupancy(tmp_path: Path) -> None:
    recipe = load_recipe(kluuvi_recipe(tmp_path))
    pipeline = Pipeline(recipe, all_stages(), tmp_path / "data")
    pipeline.run(jobs=1, progress=False)
    measured = measure(pipeline.city_dir, recipe)
    assert measured.maps_measured == 4 and measured.stages["classify"].seconds > 0
    assert measured.bytes_per_tile > 0 and measured.episodes_per_kept_map > 0
    text = plan_text(make_plan(load_recipe("helsinki"), measured), [1, 4])
    assert "viewpoints (maps): 28" in text and "projected time on    4 worker(s)" in text
    assert "past the occupancy filter as in kluuvi" in text

    # The filter's verdict without fetching: the extract's polygons, coarsely drawn, against the real run.
    shares = estimated_occupancy(recipe, build_store(resolve_extract(recipe)))
    grid = viewpoint_grid(recipe.bbox(), recipe.snapshot.size_m, recipe.snapshot.stride_m)
    real = read_json(pipeline.city_dir / "filter" / "summary.json")["occupancy_fractions"]
    assert np.abs(shares - [real[v.id] for v in grid]).max() < 0.03
    assert shares.min() > 0.1  # city blocks
    assert "by the extract's polygons: 4 maps (100%)" in plan_text(make_plan(recipe, measured, shares), [1])


def test_plan_needs_a_finished_run(tmp_path: Path) -> None:
    with pytest.raises(Exception, match="no finished run"):
        measure(tmp_path / "nothing", load_recipe("helsinki"))
