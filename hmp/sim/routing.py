"""Agents' routes around buildings: a clearance raster of the obstacle polygons, A* on a coarse grid of it.

Beyond the paper, which says nothing of it: an agent aimed straight at a goal behind a building walks into
the wall and ORCA holds it there. Each agent instead gets its own shortest path at spawn (8-connected A* on
cells whose centre keeps the agent's radius class from every polygon, then string-pulled) and aims at the
next waypoint, advancing as the one after it comes into view. Why these choices: ``docs/simulator.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numba
import numpy as np
from shapely.geometry import Polygon

from pipeline.frozen.astar import astar

ROUTING_CELL_M = 0.5
"""Side of the routing grid's cells: passages ~0.5 m wider than an agent stay open, and A* over the
~40 m of a spawn square takes ~0.1 ms."""
PIXELS_PER_CELL = 3
"""The clearance raster is this many times finer than the routing grid; odd, so each cell's centre is the
centre of a pixel."""
RADIUS_CLASS_M = 0.1
"""Radii are rounded up to a multiple of this for the grid an agent routes on: one grid per class."""
_SUBPIXEL = 16
"""OpenCV's fixed-point factor for polygon vertices (``shift=4``)."""


@dataclass(frozen=True)
class RoutingGrid:
    """Clearance to the obstacles on a raster of the map, and the coarse grids agents route on.

    Pixel ``(i, j)`` covers ``[j p, (j + 1) p) × [i p, (i + 1) p)`` of the map frame (row ``i`` counts from
    the south edge); the routing cell ``(i, j)`` likewise with the cell side, its centre the centre of pixel
    ``(3i + 1, 3j + 1)``.
    """

    clearance_m: np.ndarray
    """``(rows, cols)`` float32: each pixel centre's distance to the polygons and the map's edges, to within
    about a pixel and more often under than over (negative inside them)."""
    pixel_m: float
    """Side of a pixel."""
    _grids: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def from_polygons(
        cls, polygons: tuple[Polygon, ...], size_m: tuple[float, float], cell_m: float = ROUTING_CELL_M
    ) -> RoutingGrid:
        """Rasterise the polygons (a pixel is occupied when its centre lies in one) and take the distance
        transform: ~10-20 ms for a 200 m map."""
        pixel = cell_m / PIXELS_PER_CELL
        cols = PIXELS_PER_CELL * math.ceil(size_m[0] / cell_m - 1e-9)
        rows = PIXELS_PER_CELL * math.ceil(size_m[1] / cell_m - 1e-9)
        occupied = np.zeros((rows + 2, cols + 2), np.uint8)  # one pixel of border: the map's edge
        for polygon in polygons:
            _fill(occupied, polygon, pixel)
        x_centres = (np.arange(cols + 2) - 0.5) * pixel
        y_centres = (np.arange(rows + 2) - 0.5) * pixel
        occupied[:, (x_centres < 0) | (x_centres > size_m[0])] = 1  # beyond the map nothing is known
        occupied[(y_centres < 0) | (y_centres > size_m[1]), :] = 1
        # A 5 x 5 mask is within ~1 % of the exact transform at 1/3 of its time; near obstacles, where it
        # matters, the two agree. A polygon's edge lies between an occupied pixel centre and a free one.
        distance = cv2.distanceTransform((occupied == 0).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5)
        clearance = (distance[1:-1, 1:-1] - 0.5) * pixel
        return cls(np.ascontiguousarray(clearance, dtype=np.float32), pixel)

    @property
    def cell_m(self) -> float:
        """Side of a routing cell."""
        return self.pixel_m * PIXELS_PER_CELL

    def clearance_at(self, points: np.ndarray) -> np.ndarray:
        """``(n,)`` clearance of the pixels that hold ``(n, 2)`` map-frame points; 0 off the map."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        pixels = np.floor(points[:, ::-1] / self.pixel_m).astype(np.int64)  # (row, col)
        inside = np.all((pixels >= 0) & (pixels < self.clearance_m.shape), axis=1)
        clearance = np.zeros(len(points))
        clearance[inside] = self.clearance_m[pixels[inside, 0], pixels[inside, 1]]
        return clearance

    def free(self, radius_m: float) -> np.ndarray:
        """The routing cells whose centre keeps ``radius_m``'s class from every obstacle: ``(rows, cols)``."""
        return self._grid(radius_m)[0]

    def reachable(self, starts: np.ndarray, goals: np.ndarray, radii_m: np.ndarray) -> np.ndarray:
        """Whether each of ``(n, 2)`` starts has a route to its goal for an agent of its ``(n,)`` radius:
        both snap to free cells of one 4-connected component (what A* with its corner rule can reach)."""
        starts, goals = (np.ascontiguousarray(p, dtype=float).reshape(-1, 2) for p in (starts, goals))
        classes = np.maximum(1, np.ceil(np.asarray(radii_m) / RADIUS_CLASS_M - 1e-6)).astype(np.int64)
        reachable = np.zeros(len(classes), dtype=bool)
        for key in np.unique(classes).tolist():
            mine = classes == key
            free, labels = self._grid(key * RADIUS_CLASS_M)
            reachable[mine] = _same_component(starts[mine], goals[mine], free, labels, self.cell_m)
        return reachable

    def route(self, start: np.ndarray, goal: np.ndarray, radius_m: float) -> np.ndarray | None:
        """Waypoints ``(k, 2)`` from ``start`` to ``goal`` (the last), ``start`` left out; None if none.

        A* runs between the cells the two points snap to; the cell centres between them are string-pulled
        (each kept point is the farthest one visible, at the agent's radius, from the previous kept point).
        """
        free, labels = self._grid(radius_m)
        r0, c0 = _snap(start[0], start[1], free, self.cell_m)
        r1, c1 = _snap(goal[0], goal[1], free, self.cell_m)
        if r0 < 0 or r1 < 0 or labels[r0, c0] != labels[r1, c1]:  # no route: A* would search a whole part
            return None
        result = astar(free, (r0, c0), (r1, c1))
        if result is None:
            return None
        centres = (result.cells[1:-1, ::-1] + 0.5) * self.cell_m  # (row, col) -> (x, y)
        points = np.vstack([start, centres, goal]).astype(float)
        kept = _pull(points, self.clearance_m, self.pixel_m, float(radius_m))
        return points[kept[1:]]

    def advance(
        self,
        positions: np.ndarray,
        radii: np.ndarray,
        route: np.ndarray,
        route_end: np.ndarray,
        waypoints: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Each agent's next waypoint index, moved on past every waypoint the agent has reached (within a
        cell) or whose successor it can already see (the straight line to it keeps the agent's radius, or
        the clearance the agent has now if that is less); and whether a building now hides that waypoint
        (ORCA pushed the agent round a corner), so that its route must be planned again."""
        return _advance(
            positions, radii, route, route_end, waypoints, self.clearance_m, self.pixel_m, self.cell_m
        )

    def _grid(self, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
        """The free cells of a radius class and their 4-connected component labels (0: blocked), cached."""
        key = radius_class(radius_m)
        if key not in self._grids:
            middle = PIXELS_PER_CELL // 2
            centres = self.clearance_m[middle::PIXELS_PER_CELL, middle::PIXELS_PER_CELL]
            free = np.ascontiguousarray(centres >= key * RADIUS_CLASS_M - 1e-6)
            labels = cv2.connectedComponents(free.astype(np.uint8), connectivity=4)[1]
            self._grids[key] = (free, labels)
        return self._grids[key]


def radius_class(radius_m: float) -> int:
    """The radius class (in units of :data:`RADIUS_CLASS_M`) an agent routes with: its radius, rounded up."""
    return max(1, math.ceil(radius_m / RADIUS_CLASS_M - 1e-6))


def _fill(occupied: np.ndarray, polygon: Polygon, pixel_m: float) -> None:
    """Mark the pixels whose centre lies in ``polygon`` (holes left out), OR-ed into ``occupied``."""
    if polygon.is_empty:
        return
    west, south, east, north = polygon.bounds
    h, w = occupied.shape
    j0, i0 = max(0, math.floor(west / pixel_m)), max(0, math.floor(south / pixel_m))
    j1, i1 = min(w, math.ceil(east / pixel_m) + 2), min(h, math.ceil(north / pixel_m) + 2)
    if j0 >= j1 or i0 >= i1:
        return
    patch = np.zeros((i1 - i0, j1 - j0), np.uint8)
    # Pixel (i, j) of the padded raster has its centre at ((j - 0.5) p, (i - 0.5) p).
    offset = np.array([j0, i0]) - 0.5
    rings = [
        np.round((np.asarray(ring.coords)[:, :2] / pixel_m - offset) * _SUBPIXEL).astype(np.int32)
        for ring in (polygon.exterior, *polygon.interiors)
    ]
    cv2.fillPoly(patch, rings, 1, lineType=cv2.LINE_8, shift=4)  # even-odd: holes stay empty
    occupied[i0:i1, j0:j1] |= patch


@numba.njit(cache=True)
def _clearance_at(clearance, pixel_m, x, y):
    if x < 0.0 or y < 0.0:
        return 0.0
    i, j = int(y / pixel_m), int(x / pixel_m)
    if i >= clearance.shape[0] or j >= clearance.shape[1]:
        return 0.0
    return clearance[i, j]


@numba.njit(cache=True)
def _snap(x, y, free, cell_m):
    """The free cell ``(row, col)`` nearest the point among the one holding it and its 8 neighbours, or
    ``(-1, -1)``: a spawn keeps its radius from the polygons, but the centre of its cell may not."""
    row, col = math.floor(y / cell_m), math.floor(x / cell_m)
    best, best_row, best_col = math.inf, -1, -1
    for r in range(row - 1, row + 2):
        for c in range(col - 1, col + 2):
            if 0 <= r < free.shape[0] and 0 <= c < free.shape[1] and free[r, c]:
                d = math.hypot((c + 0.5) * cell_m - x, (r + 0.5) * cell_m - y)
                if d < best:
                    best, best_row, best_col = d, r, c
    return best_row, best_col


@numba.njit(cache=True)
def _same_component(starts, goals, free, labels, cell_m):
    out = np.zeros(len(starts), np.bool_)
    for k in range(len(starts)):
        r0, c0 = _snap(starts[k, 0], starts[k, 1], free, cell_m)
        r1, c1 = _snap(goals[k, 0], goals[k, 1], free, cell_m)
        out[k] = r0 >= 0 and r1 >= 0 and labels[r0, c0] == labels[r1, c1]
    return out


@numba.njit(cache=True)
def _visible(clearance, pixel_m, x0, y0, x1, y1, need):
    """Whether the segment keeps ``need`` from the obstacles, ends included. Sampled every half pixel near
    them; where a sample has room to spare the next one is as much further on (less a pixel), since no
    point nearer than that can be closer to an obstacle than ``need``: open streets take a few samples."""
    length = math.hypot(x1 - x0, y1 - y0)
    if length == 0.0:
        return _clearance_at(clearance, pixel_m, x0, y0) >= need
    s = 0.0
    while True:
        t = s / length
        room = _clearance_at(clearance, pixel_m, x0 + t * (x1 - x0), y0 + t * (y1 - y0))
        if room < need:
            return False
        if s >= length:
            return True
        s = min(length, s + max(0.5 * pixel_m, room - need - pixel_m))


@numba.njit(cache=True)
def _pull(points, clearance, pixel_m, need):
    """Indices of the string-pulled path: from each kept point, the farthest of the following points that
    is visible from it (the next one if none is)."""
    kept = np.empty(len(points), np.int64)
    kept[0] = 0
    n = 1
    anchor = 0
    while anchor < len(points) - 1:
        nxt = len(points) - 1
        while nxt > anchor + 1 and not _visible(
            clearance, pixel_m, points[anchor, 0], points[anchor, 1], points[nxt, 0], points[nxt, 1], need
        ):
            nxt -= 1
        kept[n] = nxt
        n += 1
        anchor = nxt
    return kept[:n]


@numba.njit(cache=True)
def _advance(positions, radii, route, route_end, waypoints, clearance, pixel_m, reach_m):
    out = route.copy()
    hidden = np.zeros(len(route), np.bool_)
    for a in range(len(route)):
        x, y = positions[a, 0], positions[a, 1]
        here = _clearance_at(clearance, pixel_m, x, y)
        need = min(radii[a], here)
        k = route[a]
        while k < route_end[a]:
            reached = math.hypot(waypoints[k, 0] - x, waypoints[k, 1] - y) <= reach_m
            if not reached and not _visible(
                clearance, pixel_m, x, y, waypoints[k + 1, 0], waypoints[k + 1, 1], need
            ):
                break
            k += 1
        out[a] = k
        hidden[a] = not _visible(clearance, pixel_m, x, y, waypoints[k, 0], waypoints[k, 1], min(0.0, here))
    return out, hidden
