"""Stage ``filter``: keep the maps whose occupied share reaches the recipe's minimum (paper: 5 %).

Rejected maps are listed with their fraction, never deleted: ``filter/summary.json`` names every map, kept
or not, and later stages read only the kept ones.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pipeline.base import atomic
from pipeline.base.images import read_json
from pipeline.jobs.stage import Stage, StageContext
from pipeline.recipe import Recipe
from pipeline.stages.occupancy import OccupancyStage

SUMMARY_FILE = "summary.json"


def is_kept(occupancy_fraction: float, min_fraction: float) -> bool:
    """Whether a map is kept: its occupied share reaches the minimum (a map exactly at it is kept)."""
    return occupancy_fraction >= min_fraction


class FilterStage(Stage):
    """One decision per map (``filter/<id>.json``), and a summary over all of them."""

    name = "filter"
    upstream = (OccupancyStage.name,)
    summary_files = (SUMMARY_FILE,)

    def settings(self, recipe: Recipe) -> dict[str, Any]:
        return {"min_fraction": recipe.occupancy.min_fraction}

    def items(self, ctx: StageContext) -> dict[str, Any]:
        return dict.fromkeys(sorted(ctx.upstream_done[OccupancyStage.name]))

    def run_item(self, ctx: StageContext, env: Any, item: str, payload: Any) -> list[Path]:
        fraction = read_json(ctx.stage_dir(OccupancyStage.name) / f"{item}.json")["occupancy_fraction"]
        path = ctx.stage_dir(self.name) / f"{item}.json"
        minimum = ctx.recipe.occupancy.min_fraction
        atomic.write_json(
            path,
            {
                "map": item,
                "occupancy_fraction": fraction,
                "min_fraction": minimum,
                "kept": is_kept(fraction, minimum),
            },
        )
        return [path]

    def finish(self, ctx: StageContext, done: dict[str, list[str]]) -> None:
        decisions = [read_json(ctx.stage_dir(self.name) / f"{item}.json") for item in sorted(done)]
        atomic.write_json(
            ctx.stage_dir(self.name) / SUMMARY_FILE,
            {
                "min_fraction": ctx.recipe.occupancy.min_fraction,
                "kept": [d["map"] for d in decisions if d["kept"]],
                "rejected": {d["map"]: d["occupancy_fraction"] for d in decisions if not d["kept"]},
                "occupancy_fractions": {d["map"]: d["occupancy_fraction"] for d in decisions},
            },
        )
