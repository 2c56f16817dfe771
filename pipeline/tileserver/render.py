"""Rendering: metatiles for the server (as renderd does), and arbitrary boxes for snapshots and ground truth.

A tile request renders its whole 8×8 metatile (one 2048 px image with a 128 px buffer) and cuts it into 64
tiles, so a cold area costs one Mapnik pass per 64 tiles and lines stay continuous across tile edges.
Mapnik maps are not thread safe: each thread keeps its own. A lock per metatile makes concurrent requests for
tiles of one metatile render it once. Tiles are cached on disk under the extract's hash and the style's hash,
written atomically, and reused across restarts.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import threading
from pathlib import Path

import cv2
import mapnik
import mercantile
import numpy as np

from pipeline.base.atomic import write_bytes
from pipeline.base.errors import TileServerError
from pipeline.tiles.png import png_problem
from pipeline.tiles.tilemath import TILE_SIZE_PX, metres_per_pixel_3857
from pipeline.tileserver.mapnik_style import BUFFER_PX, STYLE_ID, Paint, style_xml
from pipeline.tileserver.store import FeatureStore

REFERENCE_ZOOM = 20
"""carto's widths are z20 pixels (palette_facts §2); other zooms scale them (:func:`line_scale_factor`)."""

_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]
"""Full-colour RGB (never a quantised palette: classification needs exact fills), fast zlib level.
OpenCV encodes without holding the GIL, so request threads encode in parallel (Mapnik's encoder holds it)."""

Bbox = tuple[float, float, float, float]
METATILE = 8
"""Tiles per side of the metatile that one render draws (as renderd's default)."""


def line_scale_factor(metres_per_px: float) -> float:
    """``2^(z-20)`` for the (fractional) zoom of ``metres_per_px`` below z20, 1 at z20 and above."""
    zoom = math.log2(metres_per_pixel_3857(0) / metres_per_px)
    return min(1.0, 2.0 ** (zoom - REFERENCE_ZOOM))


def _load_map(store: FeatureStore, paint: Paint) -> mapnik.Map:
    m = mapnik.Map(TILE_SIZE_PX, TILE_SIZE_PX)
    try:
        mapnik.load_map_from_string(m, style_xml(str(store.path), store.extent_3857, paint))
    except RuntimeError as exc:
        raise TileServerError(f"Mapnik cannot load the style over {store.path}: {exc}") from exc
    m.buffer_size = BUFFER_PX
    # Draw exactly the box asked for (Mapnik would otherwise grow it to the image's aspect ratio).
    m.aspect_fix_mode = mapnik.aspect_fix_mode.RESPECT
    return m


def _render(m: mapnik.Map, bbox: Bbox, width: int, height: int) -> mapnik.Image:
    m.resize(width, height)
    m.zoom_to_box(mapnik.Box2d(*bbox))
    image = mapnik.Image(width, height)
    mapnik.render(m, image, line_scale_factor((bbox[2] - bbox[0]) / width))
    return image


def _rgba(image: mapnik.Image) -> np.ndarray:
    return np.frombuffer(image.to_string(), dtype=np.uint8).reshape(image.height(), image.width(), 4)


def render_image(
    store: FeatureStore, bbox_3857: Bbox, size: tuple[int, int], paint: Paint = Paint.CARTO
) -> np.ndarray:
    """The ``(height, width, 4)`` RGBA render of exactly ``bbox_3857`` at ``size = (width, height)``."""
    width, height = size
    if width <= 0 or height <= 0 or bbox_3857[2] <= bbox_3857[0] or bbox_3857[3] <= bbox_3857[1]:
        raise TileServerError(f"empty render request: bbox {bbox_3857}, size {size}")
    return _rgba(_render(_load_map(store, paint), bbox_3857, width, height)).copy()


def folder_bytes(folder: Path) -> int:
    """The bytes of the files under ``folder`` (0 if it does not exist)."""
    total, pending = 0, [folder]
    while pending:
        with contextlib.suppress(FileNotFoundError), os.scandir(pending.pop()) as entries:
            for entry in entries:
                if entry.is_dir(follow_symlinks=False):
                    pending.append(Path(entry.path))
                elif entry.is_file(follow_symlinks=False):
                    total += entry.stat(follow_symlinks=False).st_size
    return total


class TileRenderer:
    """Serves 256 px carto tiles of one store from a disk cache, rendering missing ones by metatile."""

    def __init__(
        self,
        store: FeatureStore,
        cache_dir: str | Path,
        metatile: int = METATILE,
        max_cache_bytes: int | None = None,
    ) -> None:
        if metatile < 1 or metatile & (metatile - 1):
            raise TileServerError(f"metatile must be a power of two >= 1, got {metatile}")
        self.store = store
        self.metatile = metatile
        key = f"{store.extract_sha256[:16]}-{STYLE_ID}"
        self.tile_dir = Path(cache_dir) / "tiles" / key
        self.max_cache_bytes = max_cache_bytes
        """Past this many bytes of cached tiles, new tiles are served without being kept (None: no limit)."""
        self._cached_bytes = folder_bytes(self.tile_dir) if max_cache_bytes is not None else 0
        self._full_said = False
        self._local = threading.local()
        self._locks: dict[tuple[int, int, int], threading.Lock] = {}
        self._locks_guard = threading.Lock()
        self._metatiles_rendered = 0

    @property
    def metatiles_rendered(self) -> int:
        """How many metatiles this renderer has drawn (cache hits draw none)."""
        return self._metatiles_rendered

    def tile_path(self, z: int, x: int, y: int) -> Path:
        return self.tile_dir / str(z) / str(x) / f"{y}.png"

    def tile(self, z: int, x: int, y: int) -> bytes:
        """The PNG of tile ``z/x/y``: from the cache, else by rendering its metatile once."""
        if z < 0 or not (0 <= x < 2**z and 0 <= y < 2**z):
            raise TileServerError(f"no tile {z}/{x}/{y}: x and y must lie in 0..{2**z - 1 if z >= 0 else 0}")
        cached = self._cached(z, x, y)
        if cached is not None:
            return cached
        n = min(self.metatile, 2**z)
        key = (z, x // n * n, y // n * n)
        with self._locks_guard:
            lock = self._locks.setdefault(key, threading.Lock())
        with lock:
            try:
                cached = self._cached(z, x, y)  # another thread may have rendered it while we waited
                if cached is not None:
                    return cached
                tiles = self._render_metatile(z, key[1], key[2], n)
            finally:
                # Later requests find the tiles on disk; dropping the lock keeps the table small.
                with self._locks_guard:
                    if self._locks.get(key) is lock:
                        del self._locks[key]
        return tiles[(x, y)]

    def _keeps(self, size: int) -> bool:
        """Whether a new tile of ``size`` bytes goes into the cache: not past :attr:`max_cache_bytes`
        (said once, on stderr, when the cache reaches it)."""
        with self._locks_guard:
            if self.max_cache_bytes is not None and self._cached_bytes + size > self.max_cache_bytes:
                if not self._full_said:
                    self._full_said = True
                    sys.stderr.write(
                        f"tileserver: the tile cache {self.tile_dir} holds {self._cached_bytes / 1e9:.2f} "
                        "GB, its limit: new tiles are drawn for each request and not kept (--max-cache-gib)\n"
                    )
                return False
            self._cached_bytes += size
            return True

    def _cached(self, z: int, x: int, y: int) -> bytes | None:
        try:
            data = self.tile_path(z, x, y).read_bytes()
        except FileNotFoundError:
            return None
        # A damaged file (a crash, disk trouble) is drawn again rather than served.
        return data if png_problem(data, (TILE_SIZE_PX, TILE_SIZE_PX)) is None else None

    def _map(self) -> mapnik.Map:
        m = getattr(self._local, "map", None)
        if m is None:
            m = self._local.map = _load_map(self.store, Paint.CARTO)
        return m

    def _render_metatile(self, z: int, x0: int, y0: int, n: int) -> dict[tuple[int, int], bytes]:
        west = mercantile.xy_bounds(x0, y0, z)
        east = mercantile.xy_bounds(x0 + n - 1, y0 + n - 1, z)
        bbox = (west.left, east.bottom, east.right, west.top)
        image = _render(self._map(), bbox, n * TILE_SIZE_PX, n * TILE_SIZE_PX)
        bgr = cv2.cvtColor(_rgba(image), cv2.COLOR_RGBA2BGR)  # the background is opaque: alpha is all 255
        tiles = {}
        for dy in range(n):
            for dx in range(n):
                rows = slice(dy * TILE_SIZE_PX, (dy + 1) * TILE_SIZE_PX)
                cols = slice(dx * TILE_SIZE_PX, (dx + 1) * TILE_SIZE_PX)
                ok, encoded = cv2.imencode(".png", bgr[rows, cols], _PNG_PARAMS)
                if not ok:
                    raise TileServerError(f"cannot encode tile {z}/{x0 + dx}/{y0 + dy} as PNG")
                data = encoded.tobytes()
                if self._keeps(len(data)):
                    write_bytes(self.tile_path(z, x0 + dx, y0 + dy), data, fsync=False)
                tiles[(x0 + dx, y0 + dy)] = data
        with self._locks_guard:
            self._metatiles_rendered += 1
        return tiles
