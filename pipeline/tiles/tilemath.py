"""Web-Mercator tile and pixel math for square ground-size snapshots.

mercantile does the projection and tile arithmetic; this module adds what it lacks: ground scale
(a Web-Mercator metre is ``1 / cos φ`` ground metres) and the integer pixel window of a snapshot, so that
stitching is an exact crop with no resampling.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mercantile

EARTH_RADIUS_M = 6378137.0
"""WGS84 semi-major axis, the sphere radius of EPSG:3857."""

TILE_SIZE_PX = 256
ORIGIN_SHIFT_M = math.pi * EARTH_RADIUS_M
"""Half the width of the EPSG:3857 world, in projected metres."""


def metres_per_pixel_3857(zoom: int) -> float:
    """Size of one zoom-``zoom`` pixel in EPSG:3857 metres (0.149 m at z20)."""
    return float(2 * ORIGIN_SHIFT_M / (TILE_SIZE_PX * 2**zoom))


def ground_metres_per_pixel(lat_deg: float, zoom: int) -> float:
    """Ground size of one zoom-``zoom`` pixel at latitude ``lat_deg`` (0.074 m at z20 in Helsinki)."""
    return metres_per_pixel_3857(zoom) * math.cos(math.radians(lat_deg))


@dataclass(frozen=True)
class PixelWindow:
    """A square window of global pixels at one zoom: columns ``[x0, x0+size)``, rows ``[y0, y0+size)``."""

    zoom: int
    x0: int
    y0: int
    size_px: int

    def tile_span(self) -> tuple[range, range]:
        """The tile columns and rows that cover the window."""
        xs = range(self.x0 // TILE_SIZE_PX, (self.x0 + self.size_px - 1) // TILE_SIZE_PX + 1)
        ys = range(self.y0 // TILE_SIZE_PX, (self.y0 + self.size_px - 1) // TILE_SIZE_PX + 1)
        return xs, ys

    def tiles(self) -> list[mercantile.Tile]:
        """The tiles that cover the window, row by row (north to south, west to east)."""
        xs, ys = self.tile_span()
        return [mercantile.Tile(x, y, self.zoom) for y in ys for x in xs]

    def bbox_3857(self) -> tuple[float, float, float, float]:
        """``(minx, miny, maxx, maxy)`` of the window in EPSG:3857 metres."""
        m = metres_per_pixel_3857(self.zoom)
        minx = self.x0 * m - ORIGIN_SHIFT_M
        maxy = ORIGIN_SHIFT_M - self.y0 * m
        return minx, maxy - self.size_px * m, minx + self.size_px * m, maxy

    def bbox_wgs84(self) -> tuple[float, float, float, float]:
        """``(west, south, east, north)`` of the window in degrees."""
        minx, miny, maxx, maxy = self.bbox_3857()
        west, south = mercantile.lnglat(minx, miny)
        east, north = mercantile.lnglat(maxx, maxy)
        return west, south, east, north


def global_pixel(lon: float, lat: float, zoom: int) -> tuple[float, float]:
    """Fractional global pixel coordinates (x to the east, y to the south) of a point at ``zoom``."""
    x, y = mercantile.xy(lon, lat)
    m = metres_per_pixel_3857(zoom)
    return (x + ORIGIN_SHIFT_M) / m, (ORIGIN_SHIFT_M - y) / m


def snapshot_window(lat: float, lon: float, size_m: float, zoom: int) -> PixelWindow:
    """The pixel window of a square snapshot ``size_m`` ground metres wide centred on ``(lat, lon)``.

    The side is rounded to whole pixels and the window to the pixel grid, so the snapshot is an exact crop
    of the stitched tiles; its true ground size is ``size_px * ground_metres_per_pixel(lat, zoom)``.
    """
    size_px = round(size_m / ground_metres_per_pixel(lat, zoom))
    cx, cy = global_pixel(lon, lat, zoom)
    return PixelWindow(zoom, math.floor(cx - size_px / 2 + 0.5), math.floor(cy - size_px / 2 + 0.5), size_px)
