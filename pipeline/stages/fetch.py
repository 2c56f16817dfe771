"""Stage ``fetch``: the zoom-20 tiles under each viewpoint, stitched and cropped into one snapshot.

The snapshot is the integer pixel window of :func:`~pipeline.tiles.tilemath.snapshot_window`, an exact crop
of the stitched tiles (no resampling), written as a PNG with a JSON sidecar that places it on the ground.
With ``tiles.source = "embedded"`` the stage resolves the recipe's extract, starts the embedded tile server
for the run and talks to it over HTTP like to any other server.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import mercantile
import numpy as np

from pipeline.base import atomic
from pipeline.base.images import write_png
from pipeline.jobs.stage import Stage, StageContext
from pipeline.recipe import Recipe
from pipeline.recipe.settings import EMBEDDED
from pipeline.stages.viewpoints import GRID_FILE, Viewpoint, ViewpointsStage, load_viewpoints
from pipeline.tiles.client import ClientSettings, TileClient
from pipeline.tiles.tilemath import TILE_SIZE_PX, PixelWindow, ground_metres_per_pixel, metres_per_pixel_3857
from pipeline.tiles.tilemath import snapshot_window as window_of
from pipeline.tileserver.extracts import resolve_extract
from pipeline.tileserver.mapnik_style import STYLE_ID
from pipeline.tileserver.server import DEFAULT_MAX_CONNECTIONS, EmbeddedTileServer
from pipeline.tileserver.store import extract_sha256


def stitch(window: PixelWindow, tiles: dict[mercantile.Tile, np.ndarray]) -> np.ndarray:
    """Paste the tiles that cover ``window`` into one image and crop it to the window exactly."""
    snapshot = np.empty((window.size_px, window.size_px, 3), np.uint8)
    for tile in window.tiles():
        image = tiles[tile]
        # The tile's global pixel origin, and the part of it that falls inside the window.
        tx, ty = tile.x * TILE_SIZE_PX, tile.y * TILE_SIZE_PX
        x0, y0 = max(tx, window.x0), max(ty, window.y0)
        x1 = min(tx + TILE_SIZE_PX, window.x0 + window.size_px)
        y1 = min(ty + TILE_SIZE_PX, window.y0 + window.size_px)
        snapshot[y0 - window.y0 : y1 - window.y0, x0 - window.x0 : x1 - window.x0] = image[
            y0 - ty : y1 - ty, x0 - tx : x1 - tx
        ]
    return snapshot


def snapshot_sidecar(viewpoint: Viewpoint, window: PixelWindow, source: str) -> dict[str, Any]:
    """What a later stage (or a person) needs to place the snapshot on the ground."""
    minx, miny, maxx, maxy = window.bbox_3857()
    west, south, east, north = window.bbox_wgs84()
    ground = ground_metres_per_pixel(viewpoint.lat, window.zoom)
    return {
        "viewpoint": viewpoint.id,
        "center": {"lat": viewpoint.lat, "lon": viewpoint.lon},
        "zoom": window.zoom,
        "size_px": [window.size_px, window.size_px],
        "pixel_window": {"x0": window.x0, "y0": window.y0},
        "metres_per_pixel_epsg3857": metres_per_pixel_3857(window.zoom),
        "ground_metres_per_pixel": ground,
        "ground_size_m": window.size_px * ground,
        "bbox_epsg3857": {"minx": minx, "miny": miny, "maxx": maxx, "maxy": maxy},
        "bbox_wgs84": {"west": west, "south": south, "east": east, "north": north},
        "tile_source": source,
        "tiles": [[t.x, t.y] for t in window.tiles()],
    }


@cache
def _client(settings: ClientSettings, cache_dir: Path) -> TileClient:
    """One pooled client per worker process and server, reused across items."""
    return TileClient(settings, cache_dir)


@cache
def source_identity(recipe: Recipe) -> str:
    """What the tiles show, independent of where they are served from this run (the port changes)."""
    if recipe.tiles.source != EMBEDDED:
        return recipe.tiles.source
    return f"embedded:{extract_sha256(resolve_extract(recipe))[:16]}:{STYLE_ID}"


@dataclass(frozen=True)
class FetchEnvironment:
    """What the items of one run share: the client settings for this run's server, and what it shows
    (found once, by the process that runs the stage, so that workers never look for the extract)."""

    client: ClientSettings
    source: str


def client_settings(recipe: Recipe, url_template: str, workers: int = 1) -> ClientSettings:
    """The recipe's politeness settings for a server at ``url_template``: ``tiles.concurrency`` requests in
    flight in all, shared by the ``workers`` that fetch at once."""
    t = recipe.tiles
    return ClientSettings(
        url_template=url_template,
        cache_key=hashlib.sha256(source_identity(recipe).encode()).hexdigest()[:16],
        concurrency=max(1, -(-t.concurrency // workers)),
        connect_timeout_s=t.connect_timeout_s,
        read_timeout_s=t.read_timeout_s,
        retries=t.retries,
        backoff_s=t.backoff_s,
    )


class FetchStage(Stage):
    """One item per viewpoint: ``fetch/<viewpoint>.png`` and ``fetch/<viewpoint>.json``."""

    name = "fetch"
    upstream = (ViewpointsStage.name,)

    def settings(self, recipe: Recipe) -> dict[str, Any]:
        return {"source": source_identity(recipe), "zoom": recipe.tiles.zoom}

    def items(self, ctx: StageContext) -> dict[str, Any]:
        grid = load_viewpoints(ctx.stage_dir(ViewpointsStage.name) / GRID_FILE)
        return {v.id: v for v in grid}

    @contextmanager
    def environment(self, ctx: StageContext) -> Iterator[FetchEnvironment]:
        recipe = ctx.recipe
        source = source_identity(recipe)
        if recipe.tiles.source != EMBEDDED:
            yield FetchEnvironment(client_settings(recipe, recipe.tiles.source, ctx.workers), source)
            return
        cache_dir = ctx.cache_dir("tileserver")
        # Every worker's pool holds up to its share of tiles.concurrency connections (client_settings): room
        # for twice them all, so that a recipe's politeness never meets the server's busy answer.
        connections = max(DEFAULT_MAX_CONNECTIONS, 2 * (recipe.tiles.concurrency + ctx.workers))
        with EmbeddedTileServer(
            resolve_extract(recipe),
            cache_dir=cache_dir,
            max_zoom=max(recipe.tiles.zoom, 20),
            max_connections=connections,
        ) as server:
            yield FetchEnvironment(client_settings(recipe, server.url_template, ctx.workers), source)

    def run_item(self, ctx: StageContext, env: FetchEnvironment, item: str, payload: Viewpoint) -> list[Path]:
        recipe = ctx.recipe
        window = window_of(payload.lat, payload.lon, recipe.snapshot.size_m, recipe.tiles.zoom)
        tiles = _client(env.client, ctx.cache_dir("tiles")).tiles(window.tiles())
        out = ctx.stage_dir(self.name)
        image_path, sidecar_path = out / f"{item}.png", out / f"{item}.json"
        write_png(image_path, stitch(window, tiles))
        atomic.write_json(sidecar_path, snapshot_sidecar(payload, window, env.source))
        return [image_path, sidecar_path]
