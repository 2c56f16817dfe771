"""Stage ``occupancy``: semantic raster -> binary occupancy grid (paper: building, water, sports pitch and
grass/meadow occupied, every other class free).

Only the occupied set is this stage's setting, so changing it reruns occupancy and what follows, never
fetch or classify.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.base import atomic
from pipeline.base.images import read_json, read_png, write_occupancy
from pipeline.jobs.stage import Stage, StageContext
from pipeline.recipe import Recipe
from pipeline.stages.classify import ClassifyStage


def occupancy_grid(classes: np.ndarray, occupied_ids: tuple[int, ...]) -> np.ndarray:
    """True where the class is an obstacle."""
    return np.isin(classes, np.array(occupied_ids, np.uint8))


class OccupancyStage(Stage):
    """One item per map: ``occupancy/<id>.png`` (1-bit, black = occupied) and ``occupancy/<id>.json``."""

    name = "occupancy"
    upstream = (ClassifyStage.name,)

    def settings(self, recipe: Recipe) -> dict[str, Any]:
        return {"occupied": list(recipe.occupancy.occupied_ids())}

    def items(self, ctx: StageContext) -> dict[str, Any]:
        return dict.fromkeys(sorted(ctx.upstream_done[ClassifyStage.name]))

    def run_item(self, ctx: StageContext, env: Any, item: str, payload: Any) -> list[Path]:
        classified = ctx.stage_dir(ClassifyStage.name)
        meta = read_json(classified / f"{item}.json")
        occupied = occupancy_grid(
            read_png(classified / f"{item}.png", colour=False), ctx.recipe.occupancy.occupied_ids()
        )
        out = ctx.stage_dir(self.name)
        grid = write_occupancy(out / f"{item}.png", occupied)
        sidecar = {
            **{
                k: meta[k]
                for k in (
                    "viewpoint",
                    "center",
                    "bbox_epsg3857",
                    "bbox_wgs84",
                    "grid_size_px",
                    "resolution_m",
                )
            },
            "occupied_classes": list(ctx.recipe.occupancy.occupied),
            "occupancy_fraction": float(occupied.mean()),
        }
        atomic.write_json(out / f"{item}.json", sidecar)
        return [grid, out / f"{item}.json"]
