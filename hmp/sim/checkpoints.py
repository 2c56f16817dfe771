"""Checkpoints along the global A* path: placement every D metres, reaching (each paid once), selection of
the K fed to the network, and their robot-centric features. The rules: ``docs/simulator.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np

from hmp.sim.geometry import goal_angle, segment_distance, to_robot_frame
from pipeline.dataset import EpisodeRecord, cell_to_metres
from pipeline.jobs.tables import InvalidSetting

SELECTIONS = ("sequential", "nearest")
FEATURES = 4
"""``[d, δx̃, δỹ, r_cp]``."""


@dataclass(frozen=True)
class CheckpointConfig:
    """Checkpoint settings; defaults are the paper's."""

    spacing_m: float = 15.0
    """D: arc length between checkpoints along the A* path."""
    radius_m: float = 5.0
    """r_cp: a checkpoint is reached within this distance of its centre."""
    k: int = 2
    """K: checkpoints in the robot's state."""
    selection: str = "sequential"
    """``sequential`` (last + 1, ...) or ``nearest`` (nearest with index > last)."""

    def __post_init__(self) -> None:
        if self.selection not in SELECTIONS:
            raise InvalidSetting("selection", f"{self.selection!r} is not one of {', '.join(SELECTIONS)}")
        for name in ("spacing_m", "radius_m"):
            if getattr(self, name) <= 0:
                raise InvalidSetting(name, f"{getattr(self, name)} must be positive")
        if self.k < 1:
            raise InvalidSetting("k", f"{self.k} must be at least 1")


@dataclass(frozen=True)
class Checkpoints:
    """One episode's checkpoints and goal, in the map frame."""

    centres: np.ndarray
    """``(n, 2)`` metres, in path order."""
    radius_m: float
    goal: np.ndarray
    """``(2,)`` metres: the padding checkpoint."""
    goal_radius_m: float

    def __len__(self) -> int:
        return len(self.centres)

    @cached_property  # read on every step: built once per episode
    def table(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres and radii with the goal appended as index ``n``, the padding entry."""
        centres = np.vstack([self.centres.reshape(-1, 2), self.goal[None]])
        radii = np.append(np.full(len(self), self.radius_m), self.goal_radius_m)
        return centres, radii


def path_to_metres(path: np.ndarray, height: int, resolution_m: float) -> np.ndarray:
    """``(n, 2)`` (row, col) cells as ``(n, 2)`` map-frame cell centres."""
    path = np.asarray(path)
    x, y = cell_to_metres(path[:, 0], path[:, 1], height, resolution_m)
    return np.stack([x, y], axis=-1).astype(float)


def place_along(path_xy: np.ndarray, spacing_m: float) -> np.ndarray:
    """Points every ``spacing_m`` of arc length along a polyline, strictly before its end."""
    path_xy = np.asarray(path_xy, dtype=float)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path_xy, axis=0), axis=1))])
    targets = np.arange(1, int(np.ceil(arc[-1] / spacing_m))) * spacing_m
    targets = targets[targets < arc[-1]]
    return np.stack([np.interp(targets, arc, path_xy[:, 0]), np.interp(targets, arc, path_xy[:, 1])], axis=-1)


def for_path(path_xy: np.ndarray, config: CheckpointConfig, goal_radius_m: float) -> Checkpoints:
    """The checkpoints of a metric path whose last point is the goal."""
    path_xy = np.asarray(path_xy, dtype=float)
    return Checkpoints(place_along(path_xy, config.spacing_m), config.radius_m, path_xy[-1], goal_radius_m)


def for_episode(episode: EpisodeRecord, config: CheckpointConfig, goal_radius_m: float) -> Checkpoints:
    """The checkpoints of a dataset episode, from its A* path."""
    grid = episode.map.occupied
    return for_path(
        path_to_metres(episode.path, grid.shape[0], episode.map.resolution_m), config, goal_radius_m
    )


def reach(
    checkpoints: Checkpoints, last: np.ndarray | int, start: np.ndarray, end: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Checkpoints first reached on the step ``start`` → ``end`` and the new ``last``.

    Vectorised: ``end`` (..., 2) (e.g. the 81 actions) with ``last`` broadcasting against (...). Returns
    the count of newly reached checkpoints (each pays R_checkpoint) and the updated ``last``.
    """
    start, end = np.broadcast_arrays(np.asarray(start, dtype=float), np.asarray(end, dtype=float))
    shape = np.broadcast_shapes(end.shape[:-1], np.shape(last))
    count, highest = _reach(
        np.ascontiguousarray(checkpoints.centres.reshape(-1, 2), dtype=float),
        checkpoints.radius_m,
        np.ascontiguousarray(np.broadcast_to(last, shape), dtype=np.int64).reshape(-1),
        np.ascontiguousarray(np.broadcast_to(start, (*shape, 2))).reshape(-1, 2),
        np.ascontiguousarray(np.broadcast_to(end, (*shape, 2))).reshape(-1, 2),
    )
    return count.reshape(shape), highest.reshape(shape)


@numba.njit(cache=True)
def _reach(
    centres: np.ndarray, radius: float, last: np.ndarray, starts: np.ndarray, ends: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    count = np.zeros(len(ends), dtype=np.int64)
    highest = last.copy()
    for i in range(len(ends)):
        for j in range(last[i] + 1, len(centres)):
            x, y = centres[j, 0], centres[j, 1]
            if segment_distance(starts[i, 0] - x, starts[i, 1] - y, ends[i, 0] - x, ends[i, 1] - y) <= radius:
                count[i] += 1
                highest[i] = j
    return count, highest


def select(
    checkpoints: Checkpoints, last: np.ndarray | int, position: np.ndarray, config: CheckpointConfig
) -> np.ndarray:
    """Indices into :attr:`Checkpoints.table` of the K checkpoints fed to the network (``n`` = goal)."""
    position, last = np.asarray(position, dtype=float), np.asarray(last)
    n = len(checkpoints)
    shape = np.broadcast_shapes(position.shape[:-1], last.shape)
    if config.selection == "sequential":
        index = last[..., None] + 1 + np.arange(config.k)
        return np.broadcast_to(np.minimum(index, n), (*shape, config.k))
    distance = np.linalg.norm(position[..., None, :] - checkpoints.centres.reshape(-1, 2), axis=-1)
    distance = np.where(np.arange(n) > last[..., None], distance, np.inf)
    distance = np.broadcast_to(distance, (*shape, n))
    order = np.argsort(distance, axis=-1, kind="stable")[..., : config.k]
    order = np.where(np.take_along_axis(distance, order, axis=-1) < np.inf, order, n)
    padding = np.full((*shape, config.k - order.shape[-1]), n)
    return np.concatenate([order, padding], axis=-1)


def features(checkpoints: Checkpoints, selected: np.ndarray, position: np.ndarray) -> np.ndarray:
    """``(..., K, 4)`` ``[d, δx̃, δỹ, r_cp]`` of the selected checkpoints, robot-centric (x toward goal)."""
    centres, radii = checkpoints.table
    position = np.asarray(position, dtype=float)
    angle = goal_angle(position, checkpoints.goal)
    offset = to_robot_frame(centres[selected], position[..., None, :], np.asarray(angle)[..., None])
    distance = np.linalg.norm(offset, axis=-1, keepdims=True)
    return np.concatenate([distance, offset, radii[selected][..., None]], axis=-1)
