"""``python -m pipeline plan CITY``: what a region will cost before running it.

Counts come from the recipe (viewpoints; zoom-20 tiles, counting the tiles that neighbouring snapshots share
once). Costs come from a run that already happened on this machine: the ledger records every item's
seconds, and its output files give the bytes. Projections are items x median cost, divided by the workers
for the per-map stages; the whole-dataset stages (shards, splits, card) scale with the number of maps and
run on one worker. Fetch costs are those of the measured run's tile server: a real server that renders
on demand is usually slower, so throttle (``tiles.concurrency``) and re-measure against it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.base.errors import StageError
from pipeline.jobs.ledger import Ledger
from pipeline.jobs.stage import CACHE
from pipeline.recipe import Recipe, load_recipe
from pipeline.recipe.settings import EMBEDDED
from pipeline.stages.viewpoints import viewpoint_grid
from pipeline.tiles.tilemath import ORIGIN_SHIFT_M, metres_per_pixel_3857, snapshot_window
from pipeline.tileserver.extracts import resolve_extract, with_extract_region
from pipeline.tileserver.render import METATILE
from pipeline.tileserver.store import FeatureStore, build_store
from pipeline.tileserver.truth import truth_raster

ESTIMATE_CELL_PX = 32
"""Zoom-level pixels per cell of the occupancy estimate: 32 at zoom 20 is 4.8 m (3.3 m of ground at 47° N)."""
ESTIMATE_CHUNK = 2048
"""Cells per side of one estimate render (Mapnik draws a bounded image at a time)."""
PER_MAP = ("viewpoints", "fetch", "classify", "occupancy", "filter", "previews", "pairs")
PER_DATASET = ("shards", "splits", "card")
PER_SNAPSHOT_PIXEL = ("classify", "previews")
"""Stages whose seconds grow with a stitched snapshot's pixels: a 200 m map at zoom 20 is 2 680 px wide at
60° N and 1 960 px at 47° N (tiles shrink on the ground toward the poles), so the plan scales them by the
region's pixels per snapshot over the measured city's. The maps they make are resampled to the recipe's
resolution, so occupancy and pairs do not scale. Fetch scales with the renders per map (the embedded
server's metatiles; a small region wastes much of each on its edges) or, from another server, the tiles per
map; the snapshots' bytes scale with their pixels."""
PER_SNAPSHOT_PIXEL_BYTES = ("fetch", "previews")
MIB = 1 << 20


@dataclass(frozen=True)
class StageCost:
    """Typical seconds (:func:`typical_seconds`) and mean output bytes per item of one stage, from a run."""

    seconds: float
    bytes: float
    items: int


@dataclass(frozen=True)
class Measurement:
    """What one finished city run tells about costs."""

    city_dir: Path
    stages: dict[str, StageCost]
    maps_measured: int
    kept_fraction: float
    """Maps that end up in the dataset (past the filter, with at least one episode), of those fetched."""
    episodes_per_kept_map: float
    bytes_per_tile: float
    footprint: Footprint
    """The measured city's tiles, metatiles and pixels per map (its latitude sets them)."""


def typical_seconds(seconds: Sequence[float]) -> float:
    """The mean of the fastest 90 % of items: the slowest tenth holds the one-off start-up that the first
    items of each worker pay (numba compiling, a tile server warming up), which a large run pays only once."""
    ordered = sorted(seconds)
    return float(np.mean(ordered[: max(1, math.ceil(0.9 * len(ordered)))]))


def measure(city_dir: Path, recipe: Recipe) -> Measurement:
    """Costs of the run of ``recipe`` recorded in ``city_dir`` (it must have reached the pairs stage)."""
    ledger_path = city_dir / "ledger.sqlite"
    if not ledger_path.exists():
        raise StageError(f"no finished run in {city_dir} to measure; run `make dataset CITY=helsinki` first")
    ledger = Ledger(ledger_path)
    try:
        costs = ledger.item_costs()
    finally:
        ledger.close()
    stages = {}
    for stage, rows in costs.items():
        sizes = [
            sum((city_dir / o).stat().st_size for o in outs if (city_dir / o).exists()) for _, outs in rows
        ]
        stages[stage] = StageCost(typical_seconds([s for s, _ in rows]), float(np.mean(sizes)), len(rows))
    if "pairs" not in stages or "fetch" not in stages:
        raise StageError(f"the run in {city_dir} has not reached the pairs stage; finish it to measure costs")
    maps = stages["fetch"].items
    per_map = [json.loads(p.read_text())["episodes"] for p in (city_dir / "pairs").glob("*.json")]
    with_episodes = sum(1 for n in per_map if n)
    tiles = list((city_dir / CACHE / "tiles").rglob("*.png"))
    return Measurement(
        city_dir=city_dir,
        stages=stages,
        maps_measured=maps,
        kept_fraction=with_episodes / maps,
        episodes_per_kept_map=sum(per_map) / max(1, with_episodes),
        bytes_per_tile=float(np.mean([p.stat().st_size for p in tiles])) if tiles else 0.0,
        footprint=footprint(recipe),
    )


def estimated_occupancy(recipe: Recipe, store: FeatureStore, cell_px: int = ESTIMATE_CELL_PX) -> np.ndarray:
    """Each viewpoint's occupied share, from the extract's own polygons in the truth paint, drawn in coarse
    cells of ``cell_px`` zoom-level pixels (a few metres) in chunks, without fetching a single tile.

    The filter's verdict (share >= ``occupancy.min_fraction``) then comes without the run; small buildings
    smear over a coarse cell, so shares near the threshold are approximate, and the verdict with them.
    """
    zoom, size_m = recipe.tiles.zoom, recipe.snapshot.size_m
    windows = [
        snapshot_window(v.lat, v.lon, size_m, zoom)
        for v in viewpoint_grid(recipe.bbox(), size_m, recipe.snapshot.stride_m)
    ]
    if not windows:
        return np.zeros(0)
    x0 = min(w.x0 for w in windows) // cell_px
    y0 = min(w.y0 for w in windows) // cell_px
    x1 = -(-max(w.x0 + w.size_px for w in windows) // cell_px)
    y1 = -(-max(w.y0 + w.size_px for w in windows) // cell_px)
    occupied_ids = np.array(recipe.occupancy.occupied_ids(), dtype=np.uint8)
    occupied = np.zeros((y1 - y0, x1 - x0), dtype=bool)
    cell_m = metres_per_pixel_3857(zoom) * cell_px
    for top in range(y0, y1, ESTIMATE_CHUNK):
        for left in range(x0, x1, ESTIMATE_CHUNK):
            width, height = min(ESTIMATE_CHUNK, x1 - left), min(ESTIMATE_CHUNK, y1 - top)
            minx, maxy = left * cell_m - ORIGIN_SHIFT_M, ORIGIN_SHIFT_M - top * cell_m
            bbox = (minx, maxy - height * cell_m, minx + width * cell_m, maxy)
            classes = truth_raster(store, bbox, (width, height))
            occupied[top - y0 : top - y0 + height, left - x0 : left - x0 + width] = np.isin(
                classes, occupied_ids
            )
    shares = np.empty(len(windows))
    for i, w in enumerate(windows):
        cols = slice(w.x0 // cell_px - x0, (w.x0 + w.size_px) // cell_px - x0)
        rows = slice(w.y0 // cell_px - y0, (w.y0 + w.size_px) // cell_px - y0)
        shares[i] = occupied[rows, cols].mean()
    return shares


@dataclass(frozen=True)
class Footprint:
    """What a region's snapshots cover: its maps, their distinct tiles and metatiles, pixels per snapshot."""

    maps: int
    tiles: int
    """Zoom-level tiles under all snapshots, tiles that neighbours share counted once."""
    metatiles: int
    """The embedded server's renders (``METATILE`` x ``METATILE`` tiles each) those tiles need."""
    snapshot_pixels: float
    """Pixels of one stitched snapshot at the region's centre."""


def footprint(recipe: Recipe) -> Footprint:
    """Count what ``recipe``'s viewpoints cover."""
    zoom, size_m = recipe.tiles.zoom, recipe.snapshot.size_m
    grid = viewpoint_grid(recipe.bbox(), size_m, recipe.snapshot.stride_m)
    keys = []
    for v in grid:
        xs, ys = (
            np.array(span, dtype=np.int64) for span in snapshot_window(v.lat, v.lon, size_m, zoom).tile_span()
        )
        keys.append((ys[:, None] << 32 | xs[None, :]).ravel())
    tiles = np.unique(np.concatenate(keys)) if keys else np.zeros(0, np.int64)
    metatiles = np.unique(((tiles >> 32) // METATILE) << 32 | ((tiles & 0xFFFFFFFF) // METATILE))
    box = recipe.bbox()
    centre = snapshot_window((box.south + box.north) / 2, (box.west + box.east) / 2, size_m, zoom)
    return Footprint(len(grid), len(tiles), len(metatiles), float(centre.size_px**2))


@dataclass(frozen=True)
class StagePlan:
    """One stage's projection: items, typical seconds per item, their total on one worker, and bytes."""

    stage: str
    items: float
    seconds_per_item: float
    seconds: float
    bytes: float
    per_map: bool
    """Its items run in parallel (else one item over the whole dataset, on one worker)."""


@dataclass(frozen=True)
class Plan:
    """What a region is projected to cost, from its recipe, a measured run and (optionally) its extract."""

    recipe: Recipe
    measured: Measurement
    maps: int
    tiles: int
    past_filter: float
    filter_from_extract: bool
    with_pair: float
    """Share of the maps past the filter that get a pair (from the measured run)."""
    kept: float
    episodes: float
    stages: tuple[StagePlan, ...]

    @property
    def tile_bytes(self) -> float:
        return self.tiles * self.measured.bytes_per_tile

    @property
    def total_bytes(self) -> float:
        return self.tile_bytes + sum(s.bytes for s in self.stages)

    def hours(self, workers: int) -> float:
        """Projected wall time: the per-map stages shared by ``workers``, the per-dataset ones after."""
        parallel_s = sum(s.seconds for s in self.stages if s.per_map)
        return (parallel_s / workers + sum(s.seconds for s in self.stages if not s.per_map)) / 3600


def make_plan(recipe: Recipe, measured: Measurement, shares: np.ndarray | None = None) -> Plan:
    """Project ``recipe``'s costs; ``shares`` (:func:`estimated_occupancy`) says which maps pass the
    occupancy filter, else the measured city's pass rate stands in for the region's."""
    covered, by = footprint(recipe), measured.footprint
    n_maps, n_tiles = covered.maps, covered.tiles
    measured_past_filter = measured.stages["pairs"].items
    if shares is None:
        past_filter = n_maps * measured_past_filter / measured.maps_measured
    else:
        past_filter = float((shares >= recipe.occupancy.min_fraction).sum())
    with_pair = measured.kept_fraction * measured.maps_measured / max(1, measured_past_filter)
    kept = past_filter * with_pair
    # Per-map work scales with what a map covers here against the measured city (module docstring).
    pixel_scale = covered.snapshot_pixels / by.snapshot_pixels
    if recipe.tiles.source == EMBEDDED:
        fetch_scale = (covered.metatiles / covered.maps) / (by.metatiles / by.maps)
    else:
        fetch_scale = (covered.tiles / covered.maps) / (by.tiles / by.maps)
    items = {s: (past_filter if s == "pairs" else n_maps) for s in PER_MAP}
    items["viewpoints"] = 1
    items["previews"] = n_maps * recipe.previews.fraction
    stages = []
    for stage in (*PER_MAP, *PER_DATASET):
        cost = measured.stages.get(stage)
        if cost is None:
            continue
        if stage in PER_DATASET:  # one item; the shards' work and size grow with the maps
            scale = (
                kept / max(1.0, measured.kept_fraction * measured.maps_measured) if stage == "shards" else 1
            )
            seconds = cost.seconds * scale
            stages.append(StagePlan(stage, 1, seconds, seconds, cost.bytes * scale, False))
        else:
            n = items[stage]
            seconds = cost.seconds * (
                fetch_scale if stage == "fetch" else pixel_scale if stage in PER_SNAPSHOT_PIXEL else 1
            )
            size = cost.bytes * (pixel_scale if stage in PER_SNAPSHOT_PIXEL_BYTES else 1)
            stages.append(StagePlan(stage, n, seconds, seconds * n, size * n, True))
    return Plan(recipe, measured, n_maps, n_tiles, past_filter, shares is not None, with_pair, kept,
                kept * measured.episodes_per_kept_map, tuple(stages))  # fmt: skip


def plan_city(city: str, measured_city: str, data_dir: Path) -> Plan:
    """The plan of recipe ``city`` with costs from the finished run of ``measured_city`` in ``data_dir``;
    for an embedded source, the filter's verdict from the extract's own polygons."""
    recipe = with_extract_region(load_recipe(city))
    by = with_extract_region(load_recipe(measured_city))
    shares = None
    if recipe.tiles.source == EMBEDDED:
        shares = estimated_occupancy(recipe, build_store(resolve_extract(recipe)))
    return make_plan(recipe, measure(data_dir / by.name, by), shares)


def plan_text(plan: Plan, workers: list[int]) -> str:
    """The plan as a table for people (see :func:`make_plan`)."""
    recipe, measured = plan.recipe, plan.measured
    region = recipe.bbox()
    name = measured.city_dir.name
    if plan.filter_from_extract:
        filter_line = (
            f"past the {recipe.occupancy.min_fraction:.0%} occupancy filter by the extract's polygons: "
            f"{plan.past_filter:,.0f} maps ({plan.past_filter / max(1, plan.maps):.0%})"
        )
    else:
        filter_line = f"past the occupancy filter as in {name}: {plan.past_filter:,.0f} maps"
    lines = [
        f"{recipe.name}: {region.width_m() / 1000:.1f} km x {region.height_m() / 1000:.1f} km, "
        f"snapshots of {recipe.snapshot.size_m:g} m every {recipe.snapshot.stride_m:g} m",
        f"viewpoints (maps): {plan.maps:,}   zoom-{recipe.tiles.zoom} tiles: {plan.tiles:,} "
        "(shared ones once)",
        filter_line,
        f"expected from {name} ({measured.maps_measured} maps measured): {plan.with_pair:.0%} of those with "
        f"a pair, {plan.kept:,.0f} maps kept, about {plan.episodes:,.0f} episodes",
        "",
        f"{'stage':<12}{'s/item':>9}{'items':>12}{'storage':>12}",
        f"{'tile cache':<12}{'':>9}{plan.tiles:>12,}{plan.tile_bytes / MIB:>10,.0f} M",
        *(
            f"{s.stage:<12}{s.seconds_per_item:>9.3f}{s.items:>12,.0f}{s.bytes / MIB:>10,.0f} M"
            for s in plan.stages
        ),
        f"{'total':<12}{'':>9}{'':>12}{plan.total_bytes / MIB:>10,.0f} M",
        "",
    ]
    for n in workers:
        hours = plan.hours(n)
        shown = f"{hours:8.1f} h" if hours >= 1 else f"{hours * 60:8.1f} min"
        lines.append(f"projected time on {n:>4} worker(s): {shown}")
    return "\n".join(lines)
