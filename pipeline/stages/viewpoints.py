"""Stage ``viewpoints``: a regular grid of snapshot centres over the region, with stable ids.

Rows are ``stride_m`` ground metres apart from the region's southern edge, columns ``stride_m`` apart from
its western edge, measured at each row's latitude. A row has as many columns as fit in the box's width at
its snapshots' northern edge (where a row is narrowest), and never fewer than fit in its width at its
centre latitude. So a region of w × h km (the centre/size form) gives ⌊w/s⌋ × ⌊h/s⌋ viewpoints at stride
s = size: the box's width in degrees is set at its centre, and rows north of it would otherwise lose their
last column to a few centimetres of narrowing. Those rows' last snapshots may reach past the east edge by
that narrowing (w·tan φ·h/2R: under a metre for 2 km × 2 km at 70°). The id ``r<row>c<col>`` depends only
on the recipe, so it is the same on every run.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from pipeline.jobs import atomic
from pipeline.jobs.runner import Stage, StageContext
from pipeline.recipe import Recipe, Region
from pipeline.tiles.tilemath import EARTH_RADIUS_M

GRID_FILE = "viewpoints.json"


@dataclass(frozen=True)
class Viewpoint:
    """The centre of one snapshot."""

    id: str
    row: int
    col: int
    lat: float
    lon: float


def viewpoint_grid(region: Region, size_m: float, stride_m: float) -> list[Viewpoint]:
    """Snapshot centres on a ``stride_m`` grid of ``size_m`` squares over ``region`` (the module says how
    many columns a row has)."""
    half = size_m / 2

    def fitting(width_m: float) -> int:
        return math.floor((width_m - size_m) / stride_m + 1e-9) + 1

    n_rows = fitting(region.height_m())
    at_centre = fitting(region.width_m((region.south + region.north) / 2))
    grid = []
    for row in range(max(n_rows, 0)):
        lat = region.south + math.degrees((half + row * stride_m) / EARTH_RADIUS_M)
        metres_per_degree_lon = math.radians(1) * EARTH_RADIUS_M * math.cos(math.radians(lat))
        n_cols = max(fitting(region.width_m(lat + math.degrees(half / EARTH_RADIUS_M))), at_centre)
        for col in range(max(n_cols, 0)):
            lon = region.west + (half + col * stride_m) / metres_per_degree_lon
            grid.append(Viewpoint(f"r{row:04d}c{col:04d}", row, col, round(lat, 8), round(lon, 8)))
    return grid


def load_viewpoints(path: Path) -> list[Viewpoint]:
    """Read the grid the stage wrote."""
    return [Viewpoint(**v) for v in json.loads(path.read_text())["viewpoints"]]


class ViewpointsStage(Stage):
    """Writes ``viewpoints/viewpoints.json``, the whole grid as one item."""

    name = "viewpoints"

    def settings(self, recipe: Recipe) -> dict[str, Any]:
        s = recipe.snapshot
        return {"region": asdict(recipe.bbox()), "size_m": s.size_m, "stride_m": s.stride_m}

    def items(self, ctx: StageContext) -> dict[str, Any]:
        return {"grid": None}

    def run_item(self, ctx: StageContext, env: Any, item: str, payload: Any) -> list[Path]:
        s = ctx.recipe.snapshot
        grid = viewpoint_grid(ctx.recipe.bbox(), s.size_m, s.stride_m)
        path = ctx.stage_dir(self.name) / GRID_FILE
        atomic.write_json(path, {"city": ctx.recipe.name, "viewpoints": [asdict(v) for v in grid]})
        return [path]
