"""Client for XYZ tile servers: pooled, bounded, patient with flaky servers (:mod:`.http`), cached on disk.

A tile is accepted only if it is a whole 256 x 256 PNG (:mod:`.png`, checked before decoding, so that
libpng never sees a bad body and prints nothing) that decodes, so a truncated or corrupt body is retried
like a 5xx; a tile that keeps failing raises :class:`~pipeline.base.errors.TileFetchError` naming its URL and
what was wrong. Accepted tiles go to an on-disk cache so that a re-run fetches nothing; a cached file that
no longer passes is dropped and fetched again.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import mercantile
import numpy as np

from pipeline.base import atomic
from pipeline.base.errors import TileFetchError
from pipeline.tiles import http
from pipeline.tiles.png import png_problem
from pipeline.tiles.tilemath import TILE_SIZE_PX

TILE_SIZE = (TILE_SIZE_PX, TILE_SIZE_PX)
"""Width and height of every tile accepted, in pixels."""


@dataclass(frozen=True)
class ClientSettings:
    """Politeness and patience towards one tile server."""

    url_template: str
    """XYZ URL with ``{z}``, ``{x}`` and ``{y}`` placeholders."""
    cache_key: str = ""
    """Names what the server draws, so caches of different sources never mix; defaults to the URL's hash.
    The embedded server passes the hash of its extract and style, since its port changes every run."""
    concurrency: int = 8
    """Parallel requests from one process."""
    connect_timeout_s: float = 5.0
    read_timeout_s: float = 30.0
    retries: int = 5
    """Attempts after the first one, for connection errors, timeouts, 429/5xx and undecodable bodies."""
    backoff_s: float = 0.5
    """First back-off; doubles on every retry (with jitter), capped at ``backoff_max_s``."""
    backoff_max_s: float = 30.0

    def url(self, tile: mercantile.Tile) -> str:
        """The URL of one tile."""
        return self.url_template.format(z=tile.z, x=tile.x, y=tile.y)

    def source_key(self) -> str:
        """The cache folder's name for this source."""
        return self.cache_key or hashlib.sha256(self.url_template.encode()).hexdigest()[:16]


def decode_tile(data: bytes) -> np.ndarray | None:
    """The tile as a BGR array if ``data`` is a whole, decodable 256 x 256 PNG, else ``None``."""
    if png_problem(data, TILE_SIZE) is not None:
        return None
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None or image.shape[:2] != TILE_SIZE[::-1]:
        return None
    return image


def tile_problem(data: bytes) -> str:
    """Why :func:`decode_tile` refused ``data``, for the retry's reason (only asked after a refusal)."""
    problem = png_problem(data, TILE_SIZE) or "its image data does not decode"
    return f"body of {len(data)} bytes is not a 256x256 PNG: {problem}"


class TileClient:
    """Fetches tiles from one server through one pooled session and an on-disk cache."""

    def __init__(self, settings: ClientSettings, cache_dir: Path) -> None:
        self.settings = settings
        self.cache_dir = cache_dir / settings.source_key()
        self.fetched = 0
        """Tiles downloaded (not served from the cache) by this client."""
        self._session = http.session(pool_size=settings.concurrency)

    def close(self) -> None:
        """Release pooled connections."""
        self._session.close()

    def __enter__(self) -> TileClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def cache_path(self, tile: mercantile.Tile) -> Path:
        """Where a tile is cached."""
        return self.cache_dir / str(tile.z) / str(tile.x) / f"{tile.y}.png"

    def tile(self, tile: mercantile.Tile) -> np.ndarray:
        """One tile as a BGR array, from the cache or the server."""
        path = self.cache_path(tile)
        if path.exists():
            image = decode_tile(path.read_bytes())
            if image is not None:
                return image
            path.unlink(missing_ok=True)  # corrupt cache entry (e.g. disk trouble): fetch it again
        data, image = self._download(tile)
        # The cache is validated on every read, so it needs no fsync to stay correct.
        atomic.write_bytes(path, data, fsync=False)
        self.fetched += 1
        return image

    def tiles(self, tiles: Iterable[mercantile.Tile]) -> dict[mercantile.Tile, np.ndarray]:
        """Many tiles, at most ``concurrency`` requests in flight."""
        wanted = list(dict.fromkeys(tiles))
        with ThreadPoolExecutor(max_workers=self.settings.concurrency) as pool:
            return dict(zip(wanted, pool.map(self.tile, wanted), strict=True))

    def _download(self, tile: mercantile.Tile) -> tuple[bytes, np.ndarray]:
        s = self.settings
        url = s.url(tile)

        def attempt(n: int) -> tuple[bytes, np.ndarray]:
            response = self._session.get(url, timeout=(s.connect_timeout_s, s.read_timeout_s))
            if response.status_code == 200:
                image = decode_tile(response.content)
                if image is None:
                    raise http.TryAgain(tile_problem(response.content))
                return response.content, image
            if response.status_code in http.RETRY_STATUSES:
                raise http.TryAgain(f"HTTP {response.status_code}", http.retry_after_s(response))
            raise TileFetchError(url, f"HTTP {response.status_code} (not retried)", n + 1)

        try:
            return http.retrying(attempt, s.retries, s.backoff_s, s.backoff_max_s)
        except http.GaveUp as exc:
            raise TileFetchError(url, exc.reason, exc.attempts) from exc
