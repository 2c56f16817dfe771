"""A whole city recipe: its tables, and the checks that span them against its ``[limits]``, so that a typo
cannot start unbounded work (viewpoints, cells, tiles and bytes per item)."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from pipeline.base.errors import RecipeError
from pipeline.base.tables import InvalidSetting
from pipeline.recipe.checks import metres, quantity, size
from pipeline.recipe.region import Region, grid_shape, viewpoint_rows
from pipeline.recipe.settings import (
    MAX_ZOOM,
    ClassifySettings,
    LimitSettings,
    OccupancySettings,
    PairsSettings,
    PreviewSettings,
    ShardSettings,
    SnapshotSettings,
    SplitSettings,
    TileSettings,
)
from pipeline.tiles.tilemath import TILE_SIZE_PX, ground_metres_per_pixel

MAX_UPSAMPLING = 2.0
"""Largest ground size of a tile pixel, in snapshot cells: beyond, most cells copy a neighbour's pixel and the
map claims detail its tiles do not have (zoom 20 is 1.5 cells of 0.1 m at the equator)."""
URL_PLACEHOLDERS = ("z", "x", "y")
COUNTED_ROWS = 100_000
"""Rows of the viewpoint grid the recipe check walks to count it exactly (a fraction of a second)."""
_NAME = re.compile(r"[A-Za-z0-9_-]+")
RGB_BYTES = 3


@dataclass(frozen=True)
class Recipe:
    """A validated city recipe; the checks that span tables (a region that holds a snapshot) are its own."""

    name: str
    path: Path
    region: Region | None
    """``None`` for ``region = "extract"``: the extract's own box, read by
    :func:`pipeline.tileserver.extracts.with_extract_region` before anything runs."""
    tiles: TileSettings
    snapshot: SnapshotSettings
    classify: ClassifySettings
    previews: PreviewSettings
    occupancy: OccupancySettings
    pairs: PairsSettings
    shards: ShardSettings
    splits: SplitSettings
    limits: LimitSettings
    description: str = ""
    seed: int = 0

    def __post_init__(self) -> None:
        if not _NAME.fullmatch(self.name):
            raise InvalidSetting("name", f"{self.name!r}: use ASCII letters, digits, '-' and '_' only")
        if self.seed < 0:
            raise InvalidSetting("seed", f"{self.seed} must not be negative (numpy takes seeds >= 0)")
        if self.region is None and not self.tiles.osm:
            raise InvalidSetting("region", '"extract" takes the box of tiles.osm, which names no extract')
        if self.region is not None:
            width_m, height_m = self.region.narrowest_width_m(), self.region.height_m()
            if min(width_m, height_m) < self.snapshot.size_m:
                raise InvalidSetting(
                    "region",
                    f"is {width_m:.0f} m x {height_m:.0f} m, smaller than one snapshot "
                    f"(snapshot.size_m = {self.snapshot.size_m:g})",
                )
        self._check_map_cells()
        if self.region is None:  # the checks below are made again once the extract's box is known
            return
        self._check_zoom(self.region)
        self._check_stitched_tiles(self.region)
        self._check_viewpoints(self.region)

    def _check_map_cells(self) -> None:
        """A map's cells within the limits, and a footprint that fits in a map."""
        s, limits = self.snapshot, self.limits
        side = s.side_cells()
        if side**2 > limits.max_snapshot_pixels:
            raise InvalidSetting(
                "snapshot.resolution_m",
                f"{s.resolution_m:g} gives maps of {quantity(side)} x {quantity(side)} = "
                f"{quantity(side**2)} cells (snapshot.size_m {s.size_m:g} m), more than the limit of "
                f"{quantity(limits.max_snapshot_pixels)} (raise [limits] max_snapshot_pixels to allow it)",
            )
        raster = f"a class raster of {quantity(side)} x {quantity(side)} cells"
        _refuse_item_bytes("snapshot.resolution_m", s.resolution_m, raster, side**2, limits)
        if self.pairs.footprint_px >= side:
            raise InvalidSetting(
                "pairs.footprint_px",
                f"{self.pairs.footprint_px} is not smaller than a map, {side} cells a side "
                f"(snapshot.size_m / snapshot.resolution_m)",
            )

    def _check_zoom(self, region: Region) -> None:
        """Tiles fine enough for the cells: a tile pixel at most :data:`MAX_UPSAMPLING` cells on the ground
        where pixels are largest (nearest the equator)."""
        lat, _ = region.latitudes_from_equator()
        zoom, resolution_m = self.tiles.zoom, self.snapshot.resolution_m
        pixel_m = ground_metres_per_pixel(lat, zoom)
        if pixel_m <= MAX_UPSAMPLING * resolution_m:
            return
        lowest = next(
            (
                z
                for z in range(zoom, MAX_ZOOM + 1)
                if ground_metres_per_pixel(lat, z) <= MAX_UPSAMPLING * resolution_m
            ),
            None,
        )
        advice = (
            f"use zoom {lowest} or more"
            if lowest is not None
            else f"no zoom up to {MAX_ZOOM} is; raise snapshot.resolution_m to "
            f"{ground_metres_per_pixel(lat, MAX_ZOOM) / MAX_UPSAMPLING:.3g} or more"
        )
        raise InvalidSetting(
            "tiles.zoom",
            f"{zoom}: a zoom-{zoom} pixel is {metres(pixel_m)} on the ground at latitude {lat:.4g}, more "
            f"than {MAX_UPSAMPLING:g} cells of snapshot.resolution_m {resolution_m:g} m, so the map would "
            f"claim detail its tiles lack; {advice}",
        )

    def _check_stitched_tiles(self, region: Region) -> None:
        """The tiles under one snapshot within the limits, where they are most (farthest from the equator)."""
        _, lat = region.latitudes_from_equator()
        size_m, zoom = self.snapshot.size_m, self.tiles.zoom
        size_px = round(size_m / ground_metres_per_pixel(lat, zoom))
        side = -(-(size_px - 1) // TILE_SIZE_PX) + 1  # a window of n pixels spans at most this many tiles
        what = (
            f"up to {quantity(side**2)} tiles a snapshot at latitude {lat:.4g} (snapshot.size_m {size_m:g})"
        )
        _refuse_item_bytes("tiles.zoom", zoom, what, side**2 * TILE_SIZE_PX**2 * RGB_BYTES, self.limits)

    def _check_viewpoints(self, region: Region) -> None:
        """The viewpoint grid within the limits, counted by the rows the stage lays (by a lower bound where
        they are too many to walk); and the split counts it can give."""
        s, limit = self.snapshot, self.limits.max_viewpoints

        def refuse(gives: str) -> InvalidSetting:
            return InvalidSetting(
                "snapshot.stride_m",
                f"{s.stride_m:g} gives {gives} viewpoints over the region, more than the limit of "
                f"{quantity(limit)} (raise [limits] max_viewpoints to allow it)",
            )

        n_rows, at_centre = grid_shape(region, s.size_m, s.stride_m)
        if n_rows * at_centre > limit and n_rows > COUNTED_ROWS:
            raise refuse(f"at least {quantity(n_rows * at_centre)}")
        count = sum(row.n_cols for row in viewpoint_rows(region, s.size_m, s.stride_m))
        if count > limit:
            raise refuse(quantity(count))
        asked, most = self.splits.episode_counts(), count * self.pairs.max_per_map
        if sum(asked.values()) > most:
            key = max(asked, key=lambda k: asked[k])
            raise InvalidSetting(
                f"splits.{key}",
                f"{asked[key]}: the splits ask for {sum(asked.values())} episodes, but the region gives at "
                f"most {most} ({count} viewpoints x pairs.max_per_map {self.pairs.max_per_map})",
            )

    def bbox(self) -> Region:
        """The region's box; a recipe with ``region = "extract"`` has one once the extract is found."""
        if self.region is None:
            raise RecipeError(
                str(self.path), "region", '"extract": known once the extract is found (with_extract_region)'
            )
        return self.region


def _refuse_item_bytes(key: str, value: object, what: str, n_bytes: int, limits: LimitSettings) -> None:
    """Refuse an item whose largest array (``what``, of ``n_bytes``) is beyond ``[limits] max_item_bytes``."""
    if n_bytes > limits.max_item_bytes:
        raise InvalidSetting(
            key,
            f"{value} gives {what}: {size(n_bytes)} an item, more than the limit of "
            f"{size(limits.max_item_bytes)} (raise [limits] max_item_bytes to allow it)",
        )
