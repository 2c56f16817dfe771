"""Stage ``viewpoints``: a regular grid of snapshot centres over the region, with stable ids.

Rows are ``stride_m`` ground metres apart from the region's southern edge, columns ``stride_m`` apart from
its western edge, measured at each row's latitude. A row has as many columns as fit in the box's width at
its snapshots' northern edge (where a row is narrowest), and never fewer than fit in its width at its
centre latitude. So a region of w × h km (the centre/size form) gives ⌊w/s⌋ × ⌊h/s⌋ viewpoints at stride
s = size: the box's width in degrees is set at its centre, and rows north of it would otherwise lose their
last column to a few centimetres of narrowing. Those rows' last snapshots may reach past the east edge by
that narrowing (w·tan φ·h/2R: under a metre for 2 km × 2 km at 70°). The id ``r<row>c<col>`` depends only
on the recipe, so it is the same on every run. The rows come from :func:`pipeline.recipe.viewpoint_rows`,
which the recipe check counts on load; the grid is written as it is laid, never held whole.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from pipeline.base import atomic
from pipeline.jobs.stage import Stage, StageContext
from pipeline.recipe import Recipe
from pipeline.recipe.region import Region, viewpoint_rows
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


def lay_viewpoints(region: Region, size_m: float, stride_m: float) -> Iterator[Viewpoint]:
    """Snapshot centres on a ``stride_m`` grid of ``size_m`` squares over ``region``, row by row (the module
    says how many columns a row has)."""
    half = size_m / 2
    for row, lat, n_cols in viewpoint_rows(region, size_m, stride_m):
        metres_per_degree_lon = math.radians(1) * EARTH_RADIUS_M * math.cos(math.radians(lat))
        for col in range(n_cols):
            lon = region.west + (half + col * stride_m) / metres_per_degree_lon
            yield Viewpoint(f"r{row:04d}c{col:04d}", row, col, round(lat, 8), round(lon, 8))


def viewpoint_grid(region: Region, size_m: float, stride_m: float) -> list[Viewpoint]:
    """The whole grid of :func:`lay_viewpoints` as a list."""
    return list(lay_viewpoints(region, size_m, stride_m))


def write_viewpoints(path: Path, city: str, grid: Iterable[Viewpoint]) -> None:
    """Write ``{"city", "viewpoints"}`` atomically, one viewpoint at a time, in exactly the bytes of
    :func:`pipeline.base.atomic.write_json` on the whole list (sorted keys, indent 1)."""
    with atomic.atomic_path(path) as tmp, tmp.open("w", encoding="utf-8") as out:
        out.write(f'{{\n "city": {json.dumps(city)},\n "viewpoints": [')
        empty = True
        for viewpoint in grid:
            item = json.dumps(asdict(viewpoint), indent=1, sort_keys=True).replace("\n", "\n  ")
            out.write(("\n  " if empty else ",\n  ") + item)
            empty = False
        out.write("]\n}\n" if empty else "\n ]\n}\n")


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
        path = ctx.stage_dir(self.name) / GRID_FILE
        write_viewpoints(path, ctx.recipe.name, lay_viewpoints(ctx.recipe.bbox(), s.size_m, s.stride_m))
        return [path]
