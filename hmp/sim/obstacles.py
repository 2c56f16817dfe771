"""Static obstacles for ORCA: polygons traced from the occupancy grid, and distances to them for spawning.

RVO2 sees buildings as polygons, not cells. :func:`trace_obstacles` traces the occupied regions with OpenCV,
simplifies them with shapely and grows them just enough that every occupied cell lies inside a polygon: an
agent that keeps its radius from the polygons never has its centre in an occupied cell. Polygons are in
metres in the map frame (x east, y north, origin at the south-west corner; see
:mod:`pipeline.frozen.dataset`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon
from shapely.geometry.polygon import orient

from hmp.sim.routing import RoutingGrid

DEFAULT_TOLERANCE_M = 0.2
"""Douglas-Peucker tolerance (m), for up to ~2.4 times this added around obstacles. At 0.1 m cells, 0.1 keeps
the staircase of slanted walls (~4 times the vertices, ~20 times RVO2's obstacle-tree time); 0.2 drops it
and adds 3-5 % to the occupied area of the Helsinki maps."""


def trace_obstacles(
    occupied: np.ndarray, resolution_m: float, tolerance_m: float = DEFAULT_TOLERANCE_M
) -> list[Polygon]:
    """The occupied cells as simplified polygons in metres, exteriors counter-clockwise, holes clockwise.

    The union of the polygons covers every occupied cell: the traced outlines (through boundary cell
    centres) are grown by half a cell diagonal (plus the half cell of a first, coarse simplification),
    simplified, then grown by the tolerance, which undoes any inward cut of the simplification. Free gaps
    narrower than about three cells plus twice the tolerance may close.
    """
    grid = np.ascontiguousarray(occupied, dtype=np.uint8)
    contours, hierarchy = cv2.findContours(grid, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return []
    # RETR_CCOMP: outer outlines (no parent) and the outlines of their holes, both through the centres of
    # occupied boundary cells. A hole's outline takes half of each cell around it (and a one-cell spike
    # into the hole entirely), so a band of half a cell diagonal along its trace is kept before the hole
    # is cut out of its own outer outline only (an island in a hole is an outer outline of its own);
    # growing the result by as much gives the outer cells' halves back.
    # The traces' staircases are first cut to within a cell of them (a cheap pass in OpenCV that leaves
    # shapely a fifth of the vertices); every distance below grows by as much to keep the cover.
    reach = resolution_m * (math.sqrt(0.5) + _PRESIMPLIFY_CELLS)
    contours = [cv2.approxPolyDP(c, _PRESIMPLIFY_CELLS, closed=True) for c in contours]
    traces = [_metres(c, grid.shape[0], resolution_m) for c in contours]
    outlines = [_outline(points) for points in traces]
    links = hierarchy[0]  # [next, previous, first child, parent] per contour
    pieces = []
    for index in np.flatnonzero(links[:, 3] < 0):
        holes, child = [], links[index][2]
        while child >= 0:
            band = _grow(LineString(np.vstack([traces[child], traces[child][:1]])), reach)
            holes.append(outlines[child].difference(band))
            child = links[child][0]
        pieces.append(outlines[index].difference(shapely.union_all(holes)) if holes else outlines[index])
    solid = shapely.union_all(pieces)
    grown = _grow(solid, reach)
    covering = _grow(_simplify(grown, tolerance_m), tolerance_m)
    return [orient(p, 1.0) for p in getattr(covering, "geoms", [covering]) if not p.is_empty]


_PRESIMPLIFY_CELLS = 0.5


def _grow(geometry: shapely.Geometry, distance_m: float) -> shapely.Geometry:
    """Grow outward by at least ``distance_m`` everywhere and at most ``√2 distance_m`` (shrink if < 0).

    Mitred corners keep the vertex count low; clipping them at the distance keeps acute corners from
    growing long spikes (the clip line is tangent to the round buffer, so that is still covered); square
    caps keep collapsed outlines (points, segments) to a few vertices and cover their round caps too. A
    zero-area sliver (a one-cell-wide outline traced out and back) has joins of no direction; GEOS handles
    them, only raising the floating-point flag that shapely would turn into a warning.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        return geometry.buffer(distance_m, cap_style="square", join_style="mitre", mitre_limit=1.0)


def _simplify(geometry: shapely.Geometry, tolerance_m: float) -> shapely.Geometry:
    """Douglas-Peucker on every ring on its own (``cv2.approxPolyDP``), each kept within the tolerance.

    A ring and its simplification are then within the tolerance of each other both ways, so every point
    that changes sides lies within the tolerance of the new rings, and growing by the tolerance covers it.
    GEOS's topology-preserving simplifier gives no such bound (1.5 times the tolerance on a Helsinki map).
    Rings that collapse to a point or a segment are kept as such; collapsed holes are filled.
    """
    parts = []
    for polygon in shapely.get_parts(geometry):
        rings = [_douglas_peucker(r, tolerance_m) for r in (polygon.exterior, *polygon.interiors)]
        holes = [r for r in rings[1:] if len(r) >= 3]
        parts.append(
            _outline(rings[0]) if len(rings[0]) < 3 else shapely.make_valid(Polygon(rings[0], holes))
        )
    return shapely.GeometryCollection(parts)


def _douglas_peucker(ring: shapely.LinearRing, tolerance_m: float) -> np.ndarray:
    points = np.asarray(ring.coords, dtype=np.float32)[:-1].reshape(-1, 1, 2)
    return cv2.approxPolyDP(points, tolerance_m, closed=True).reshape(-1, 2).astype(float)


def _metres(contour: np.ndarray, height: int, resolution_m: float) -> np.ndarray:
    """OpenCV contour points (col, row) as cell centres in the map frame."""
    cols, rows = contour[:, 0, 0], contour[:, 0, 1]
    return np.column_stack([(cols + 0.5) * resolution_m, (height - rows - 0.5) * resolution_m])


def _outline(points: np.ndarray) -> shapely.Geometry:
    """A traced outline as a valid geometry; one- or two-cell-wide outlines collapse to points and lines."""
    if len(points) == 1:
        return Point(points[0])
    if len(points) == 2:
        return LineString(points)
    return shapely.make_valid(Polygon(points))


def rvo_rings(polygons: list[Polygon]) -> list[np.ndarray]:
    """Vertex rings as RVO2 wants them: an exterior counter-clockwise, each hole clockwise, unclosed.

    A clockwise ring is an obstacle seen from inside, which is what a courtyard is to an agent in it.
    """
    rings = []
    for polygon in polygons:
        oriented = orient(polygon, 1.0)
        for ring in (oriented.exterior, *oriented.interiors):
            rings.append(np.asarray(ring.coords)[:-1])
    return rings


EDGE_WALL_M = 1.0
"""Thickness of the walls just outside the map's edges."""


def map_edge_walls(size_m: tuple[float, float], thickness_m: float = EDGE_WALL_M) -> tuple[Polygon, ...]:
    """Four walls just outside the map, so that ORCA keeps agents on it: beyond the map's edge nothing is
    known (an agent there would walk through whatever buildings the next map holds)."""
    w, h, t = size_m[0], size_m[1], thickness_m
    walls = (
        shapely.box(-t, -t, 0, h + t),
        shapely.box(w, -t, w + t, h + t),
        shapely.box(0, -t, w, 0),
        shapely.box(0, h, w, h + t),
    )
    return tuple(orient(wall, 1.0) for wall in walls)


@dataclass(frozen=True)
class StaticObstacles:
    """A map's static obstacles for the crowd: the polygons RVO2 avoids, and distances to them for spawning.

    Built once per map (:meth:`from_grid`) and shared by every episode on it.
    """

    polygons: tuple[Polygon, ...]
    """Covering polygons in metres, map frame (:func:`trace_obstacles`), and the walls around the map
    (:func:`map_edge_walls`)."""
    size_m: tuple[float, float]
    """The map's width and height: beyond them nothing is known, so nothing is placed there."""

    @classmethod
    def from_grid(
        cls, occupied: np.ndarray, resolution_m: float, tolerance_m: float = DEFAULT_TOLERANCE_M
    ) -> StaticObstacles:
        height, width = occupied.shape
        size = (width * resolution_m, height * resolution_m)
        polygons = tuple(trace_obstacles(occupied, resolution_m, tolerance_m)) + map_edge_walls(size)
        return cls(polygons, size)

    @cached_property
    def routing(self) -> RoutingGrid:
        """The grid agents plan their routes on (:mod:`hmp.sim.routing`), built on first use."""
        return RoutingGrid.from_polygons(self.polygons, self.size_m)

    @cached_property
    def _union(self) -> shapely.Geometry:
        union = shapely.union_all(self.polygons)
        shapely.prepare(union)  # indexed distance queries
        return union

    @cached_property
    def _tree(self) -> shapely.STRtree:
        return shapely.STRtree(self.polygons)

    def room_m(self, points: np.ndarray) -> np.ndarray:
        """Distance from ``(n, 2)`` map-frame points to the polygons: 0 inside one, -inf off the map."""
        points = np.asarray(points, dtype=float)
        inside = np.all((points >= 0) & (points <= self.size_m), axis=-1)
        room = np.full(len(points), -np.inf)
        room[inside] = (
            shapely.distance(self._union, shapely.points(points[inside])) if self.polygons else np.inf
        )
        return room

    def clip(self, bounds: tuple[float, float, float, float]) -> StaticObstacles:
        """The obstacles within a ``(west, south, east, north)`` box, for a crowd that lives inside it.

        RVO2's obstacle tree takes time quadratic in the vertex count (~40-700 ms for a whole 200 m map),
        so the crowd hands it only the part around its agents (~1 ms). Distances from points inside the
        box are unchanged up to the points' distance from the box's edges.
        """
        window = shapely.box(*bounds)
        near = np.asarray(self.polygons, dtype=object)[self._tree.query(window)]
        parts = shapely.get_parts(shapely.intersection(near, window))
        kept = parts[shapely.get_type_id(parts) == shapely.GeometryType.POLYGON]
        return StaticObstacles(tuple(orient(p, 1.0) for p in kept if not p.is_empty), self.size_m)
