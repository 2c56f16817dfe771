"""Geometry for states and rewards: the robot-centric frame, disc–disc closest approach over a step, and
obstacle clearance; vectorised over agents and the 81 candidates (``docs/simulator.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from hmp.sim.entities import EntityType

OBSTACLE = int(EntityType.OBSTACLE)
"""The obstacle column of per-type gaps, as a plain int for compiled code."""


def goal_angle(position: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """The angle of the robot-to-goal direction (the robot-centric frame's x axis) in the map frame."""
    delta = np.asarray(goal, dtype=float) - np.asarray(position, dtype=float)
    return np.arctan2(delta[..., 1], delta[..., 0])


def rotate(vectors: np.ndarray, angle_rad: np.ndarray | float) -> np.ndarray:
    """Rotate ``(..., 2)`` vectors counter-clockwise by ``angle``."""
    v = np.asarray(vectors, dtype=float)
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    c, s = np.asarray(c)[..., None], np.asarray(s)[..., None]
    return np.concatenate([c * v[..., :1] - s * v[..., 1:], s * v[..., :1] + c * v[..., 1:]], axis=-1)


def to_robot_frame(points: np.ndarray, origin: np.ndarray, angle_rad: np.ndarray | float) -> np.ndarray:
    """Map-frame points in the frame at ``origin`` whose x axis has map angle ``angle``."""
    return rotate(np.asarray(points, dtype=float) - origin, -np.asarray(angle_rad))


def from_robot_frame(points: np.ndarray, origin: np.ndarray, angle_rad: np.ndarray | float) -> np.ndarray:
    """The inverse of :func:`to_robot_frame`."""
    return rotate(points, angle_rad) + origin


def velocity_to_robot_frame(velocity: np.ndarray, angle_rad: np.ndarray | float) -> np.ndarray:
    """Map-frame velocities in the robot-centric frame: a rotation only."""
    return rotate(velocity, -np.asarray(angle_rad))


def velocity_from_robot_frame(velocity: np.ndarray, angle_rad: np.ndarray | float) -> np.ndarray:
    """The inverse of :func:`velocity_to_robot_frame`."""
    return rotate(velocity, angle_rad)


@dataclass(frozen=True)
class ObstacleField:
    """Distance from every cell centre to the nearest occupied cell centre, for clearance look-ups.

    Built once per map with ``cv2.distanceTransform`` (L2, precise mask: the exact Euclidean transform).
    An occupied cell counts as a disc of radius half a cell around its centre (within 0.02 m of the
    square at 0.1 m cells), so clearance is the centre distance minus half a cell. At a point between
    cell centres the field is read at the containing cell and lowered by the point's offset from that
    centre (the transform is 1-Lipschitz): exact at cell centres, never an overestimate elsewhere (so a
    collision is never missed), at most ``√2 · resolution`` low. Points off the map count as obstacles.
    """

    centre_distance_m: np.ndarray
    """``(height, width)`` float32: 0 on occupied cells, inf everywhere on a map with none."""
    resolution_m: float

    @classmethod
    def from_grid(cls, occupied: np.ndarray, resolution_m: float) -> ObstacleField:
        free = np.ascontiguousarray(~np.asarray(occupied, dtype=bool), dtype=np.uint8)
        distance: np.ndarray
        if free.all():  # no zero pixel: the transform has nothing to measure to
            distance = np.full(free.shape, np.inf, dtype=np.float32)
        else:
            distance = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        return cls(centre_distance_m=distance * np.float32(resolution_m), resolution_m=float(resolution_m))

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Distance from map-frame ``(..., 2)`` points to the nearest occupied cell (< 0 inside one)."""
        points = np.asarray(points, dtype=float)
        height, width = self.centre_distance_m.shape
        res = self.resolution_m
        col = np.floor(points[..., 0] / res).astype(np.int64)
        row = (height - 1 - np.floor(points[..., 1] / res)).astype(np.int64)
        inside = (row >= 0) & (row < height) & (col >= 0) & (col < width)
        row, col = np.clip(row, 0, height - 1), np.clip(col, 0, width - 1)
        centre = np.stack([(col + 0.5) * res, (height - row - 0.5) * res], axis=-1)
        offset = np.linalg.norm(points - centre, axis=-1)
        centre_distance = self.centre_distance_m[row, col].astype(float)
        return np.where(inside, centre_distance - offset, 0.0) - res / 2

    def min_gap_along(self, start: np.ndarray, end: np.ndarray, radius_m: float) -> np.ndarray:
        """The smallest robot–obstacle gap over a straight step from ``start`` to ``end`` (``(..., 2)``).

        Each segment is sampled every half cell from its start, and at its end, so no cell is stepped
        over, and a segment gets the same samples whatever else is in the call (a step and the 81-action
        look-ahead then agree to the last bit).
        """
        start, end = np.broadcast_arrays(np.asarray(start, dtype=float), np.asarray(end, dtype=float))
        flat = _min_gaps_along(
            self.centre_distance_m, self.resolution_m, start.reshape(-1, 2), end.reshape(-1, 2), radius_m
        )
        return flat.reshape(start.shape[:-1])

    def farthest_clear(
        self,
        starts: np.ndarray,
        points: np.ndarray,
        first: np.ndarray,
        last: np.ndarray,
        radius_m: float,
        margin_m: float = 0.0,
    ) -> np.ndarray:
        """``(A,)`` for each of ``starts`` ``(A, 2)``, the largest k in ``[first, last]`` whose point
        ``points[k]`` a disc of ``radius_m`` reaches in a straight line without touching an obstacle;
        ``last`` where none does.

        A point is reached when every point of the segment keeps a gap above the required one: 0, or with
        ``margin_m`` the smaller of it and half the gap at the start (a disc with less room may still move
        off a wall, never toward it). The segment is marched by its clearance (sphere tracing, at least half
        a cell a stride), so open space costs a few reads and a blocked segment ends at the first wall.
        """
        return _farthest_clear(
            self.centre_distance_m,
            self.resolution_m,
            np.ascontiguousarray(starts, dtype=float).reshape(-1, 2),
            np.ascontiguousarray(points, dtype=float).reshape(-1, 2),
            np.ascontiguousarray(first, dtype=np.int64).reshape(-1),
            np.ascontiguousarray(last, dtype=np.int64).reshape(-1),
            float(radius_m),
            float(margin_m),
        )


def step_gaps(
    field: ObstacleField,
    start: np.ndarray,
    ends: np.ndarray,
    radius_m: float,
    agents_start: np.ndarray,
    agents_end: np.ndarray,
    agent_radii: np.ndarray,
    agent_types: np.ndarray,
) -> np.ndarray:
    """``(A, 4)`` per-type minimum gaps over a step, for a robot moving from ``start`` to each of ``ends``.

    Indexed by :class:`~hmp.sim.entities.EntityType`, +inf where a type is absent. Agents: the closest
    approach of two discs moving linearly over the step (their relative position is linear in time, so its
    minimum norm is a point-to-segment distance, CrowdNav's ``point_to_segment_dist``). Obstacles:
    :meth:`ObstacleField.min_gap_along`. One compiled pass serves the env's step (A = 1) and the
    look-ahead's 81 candidates; it does in one loop what a dozen numpy calls did, which was most of the
    time of a step.
    """
    ends = np.ascontiguousarray(np.reshape(ends, (-1, 2)), dtype=float)
    return _step_gaps(
        field.centre_distance_m,
        field.resolution_m,
        np.asarray(start, dtype=float),
        ends,
        float(radius_m),
        np.ascontiguousarray(agents_start, dtype=float).reshape(-1, 2),
        np.ascontiguousarray(agents_end, dtype=float).reshape(-1, 2),
        np.ascontiguousarray(agent_radii, dtype=float).reshape(-1),
        np.ascontiguousarray(agent_types, dtype=np.int64).reshape(-1),
    )


@numba.njit(cache=True)
def _clearance(centre_distance: np.ndarray, res: float, x: float, y: float) -> float:
    """:meth:`ObstacleField.clearance` of one point."""
    height, width = centre_distance.shape
    col = math.floor(x / res)
    row = height - 1 - math.floor(y / res)
    if row < 0 or row >= height or col < 0 or col >= width:
        return -res / 2
    offset = math.hypot(x - (col + 0.5) * res, y - (height - row - 0.5) * res)
    return float(centre_distance[row, col]) - offset - res / 2


@numba.njit(cache=True)
def _min_gap_along_one(
    centre_distance: np.ndarray, res: float, x0: float, y0: float, x1: float, y1: float, radius: float
) -> float:
    dx, dy = x1 - x0, y1 - y0
    length = math.hypot(dx, dy)
    spacing = res / 2
    best = _clearance(centre_distance, res, x1, y1)
    k = 0
    while k * spacing < length:
        fraction = k * spacing / length
        best = min(best, _clearance(centre_distance, res, x0 + fraction * dx, y0 + fraction * dy))
        k += 1
    return best - radius


@numba.njit(cache=True)
def _min_gaps_along(
    centre_distance: np.ndarray, res: float, starts: np.ndarray, ends: np.ndarray, radius: float
) -> np.ndarray:
    out = np.empty(len(starts))
    for i in range(len(starts)):
        out[i] = _min_gap_along_one(
            centre_distance, res, starts[i, 0], starts[i, 1], ends[i, 0], ends[i, 1], radius
        )
    return out


@numba.njit(cache=True)
def _reaches(
    centre_distance: np.ndarray,
    res: float,
    x0: float,
    y0: float,
    x1: float,
    y1: float,
    radius: float,
    required: float,
) -> bool:
    """Whether a disc of ``radius`` moves from (x0, y0) to (x1, y1) in a straight line with a gap above
    ``required`` (≥ 0) throughout.

    The clearance is a lower bound of the true distance, which is 1-Lipschitz, so a gap g at one point
    leaves the next g − required of the segment above it."""
    dx, dy = x1 - x0, y1 - y0
    length = math.hypot(dx, dy)
    travelled = 0.0
    while True:
        fraction = travelled / length if length > 0 else 0.0
        gap = _clearance(centre_distance, res, x0 + fraction * dx, y0 + fraction * dy) - radius - required
        if gap <= 0:
            return False
        if travelled >= length:
            return True
        travelled = min(travelled + max(gap, res / 2), length)


@numba.njit(cache=True)
def _farthest_clear(
    centre_distance: np.ndarray,
    res: float,
    starts: np.ndarray,
    points: np.ndarray,
    first: np.ndarray,
    last: np.ndarray,
    radius: float,
    margin: float,
) -> np.ndarray:
    out = last.copy()
    for a in range(len(starts)):
        x0, y0 = starts[a, 0], starts[a, 1]
        required = 0.0
        if margin > 0:
            required = min(margin, max(_clearance(centre_distance, res, x0, y0) - radius, 0.0) / 2)
        for k in range(last[a], first[a] - 1, -1):
            if _reaches(centre_distance, res, x0, y0, points[k, 0], points[k, 1], radius, required):
                out[a] = k
                break
    return out


@numba.njit(cache=True)
def segment_distance(x0: float, y0: float, x1: float, y1: float) -> float:
    """The smallest ``|start + s (end − start)|`` for s in [0, 1]: a point's closest approach to a segment."""
    dx, dy = x1 - x0, y1 - y0
    dd = dx * dx + dy * dy
    s = 0.0
    if dd > 0:
        s = min(max(-(x0 * dx + y0 * dy) / dd, 0.0), 1.0)
    return math.hypot(x0 + s * dx, y0 + s * dy)


@numba.njit(cache=True)
def _step_gaps(
    centre_distance: np.ndarray,
    res: float,
    start: np.ndarray,
    ends: np.ndarray,
    radius: float,
    agents_start: np.ndarray,
    agents_end: np.ndarray,
    agent_radii: np.ndarray,
    agent_types: np.ndarray,
) -> np.ndarray:
    out = np.full((len(ends), 4), np.inf)
    for a in range(len(ends)):
        for i in range(len(agents_start)):
            gap = (
                segment_distance(
                    agents_start[i, 0] - start[0],
                    agents_start[i, 1] - start[1],
                    agents_end[i, 0] - ends[a, 0],
                    agents_end[i, 1] - ends[a, 1],
                )
                - radius
                - agent_radii[i]
            )
            kind = agent_types[i]
            if gap < out[a, kind]:
                out[a, kind] = gap
        out[a, OBSTACLE] = _min_gap_along_one(
            centre_distance, res, start[0], start[1], ends[a, 0], ends[a, 1], radius
        )
    return out
