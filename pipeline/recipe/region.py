"""Where a recipe's maps are: the ``[region]`` box and the grid of viewpoints laid over it."""

from __future__ import annotations

import math
import typing
from collections.abc import Iterator
from dataclasses import dataclass
from typing import NamedTuple

from pipeline.recipe.checks import KM
from pipeline.tiles.tilemath import EARTH_RADIUS_M

MAX_MERCATOR_LAT = 85.0511287798


@dataclass(frozen=True)
class Region:
    """A WGS84 bounding box, in degrees."""

    west: float
    south: float
    east: float
    north: float

    def width_m(self, lat: float | None = None) -> float:
        """East-west ground extent at latitude ``lat`` (default: the southern edge, the widest for φ > 0)."""
        lat = self.south if lat is None else lat
        return math.radians(self.east - self.west) * 6378137.0 * math.cos(math.radians(lat))

    def height_m(self) -> float:
        """North-south ground extent."""
        return math.radians(self.north - self.south) * 6378137.0

    def narrowest_width_m(self) -> float:
        """East-west extent along the edge farther from the equator."""
        return min(self.width_m(self.south), self.width_m(self.north))

    def latitudes_from_equator(self) -> tuple[float, float]:
        """The smallest and the largest ``|latitude|`` in the box: where Mercator pixels are largest and
        smallest on the ground."""
        nearest = 0.0 if self.south <= 0 <= self.north else min(abs(self.south), abs(self.north))
        return nearest, max(abs(self.south), abs(self.north))

    def contains(self, other: Region) -> bool:
        """Whether ``other`` lies inside this box."""
        return (
            self.west <= other.west
            and self.south <= other.south
            and other.east <= self.east
            and other.north <= self.north
        )


class GridRow(NamedTuple):
    """One row of the viewpoint grid: its number, its centres' latitude and its number of columns."""

    row: int
    lat: float
    n_cols: int


def _fitting(extent_m: float, size_m: float, stride_m: float) -> int:
    """How many ``size_m`` squares ``stride_m`` apart fit in ``extent_m`` (a few nm of rounding forgiven)."""
    return math.floor((extent_m - size_m) / stride_m + 1e-9) + 1


def grid_shape(region: Region, size_m: float, stride_m: float) -> tuple[int, int]:
    """``(rows, columns at the centre latitude)`` of the viewpoint grid; every row has at least the latter,
    so their product is a lower bound on the viewpoints, found without walking the rows."""
    rows = _fitting(region.height_m(), size_m, stride_m)
    return max(rows, 0), max(_fitting(region.width_m((region.south + region.north) / 2), size_m, stride_m), 0)


def viewpoint_rows(region: Region, size_m: float, stride_m: float) -> Iterator[GridRow]:
    """The rows of the viewpoint grid over ``region`` (:mod:`pipeline.stages.viewpoints` says how many
    columns a row has): the stage lays its grid by them and the recipe check counts them, so the count
    refused or allowed on load is the grid's own."""
    half = size_m / 2
    n_rows, at_centre = grid_shape(region, size_m, stride_m)
    for row in range(n_rows):
        lat = region.south + math.degrees((half + row * stride_m) / EARTH_RADIUS_M)
        narrowest = region.width_m(lat + math.degrees(half / EARTH_RADIUS_M))
        yield GridRow(row, lat, max(_fitting(narrowest, size_m, stride_m), at_centre))


@dataclass(frozen=True)
class RegionTable:
    """The ``[region]`` table as written: a bbox, or a centre and a size; it must make a Web Mercator box."""

    west: float | None = None
    south: float | None = None
    east: float | None = None
    north: float | None = None
    center_lat: float | None = None
    center_lon: float | None = None
    width_km: float | None = None
    height_km: float | None = None

    def __post_init__(self) -> None:
        west, south, east, north = self._bounds()
        if not (-180 <= west <= 180 and -180 <= east <= 180):
            raise ValueError(f"longitudes {west}, {east} are outside -180..180")
        if not (
            -MAX_MERCATOR_LAT <= south <= MAX_MERCATOR_LAT and -MAX_MERCATOR_LAT <= north <= MAX_MERCATOR_LAT
        ):
            raise ValueError(f"latitudes {south}, {north} are outside Web Mercator's ±85.05")
        if west >= east:
            raise ValueError(f"west {west} must be less than east {east} (inverted or empty)")
        if south >= north:
            raise ValueError(f"south {south} must be less than north {north} (inverted or empty)")

    def region(self) -> Region:
        """The box the table describes."""
        return Region(*self._bounds())

    def _bounds(self) -> tuple[float, float, float, float]:
        """``(west, south, east, north)`` as written, or around the centre; either form, not both."""
        bbox = (self.west, self.south, self.east, self.north)
        centre = (self.center_lat, self.center_lon, self.width_km, self.height_km)
        if all(v is None for v in centre) and all(v is not None for v in bbox):
            return typing.cast(tuple[float, float, float, float], bbox)
        if not (all(v is None for v in bbox) and all(v is not None for v in centre)):
            raise ValueError(
                "give either west, south, east and north, or center_lat, center_lon, width_km and height_km"
            )
        lat, lon, width_km, height_km = typing.cast(tuple[float, float, float, float], centre)
        if width_km <= 0 or height_km <= 0:
            raise ValueError(f"size {width_km} km x {height_km} km is empty")
        half_lat = math.degrees(height_km * KM / 2 / 6378137.0)
        half_lon = math.degrees(width_km * KM / 2 / (6378137.0 * math.cos(math.radians(lat))))
        return lon - half_lon, lat - half_lat, lon + half_lon, lat + half_lat
