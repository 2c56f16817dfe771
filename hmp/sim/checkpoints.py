"""Checkpoints along the global A* path: placement every D metres, reaching (each paid once), selection of
the K fed to the network, and their robot-centric features. The rules: ``docs/simulator.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from hmp.sim.geometry import ObstacleField, goal_angle, to_robot_frame
from pipeline.base.tables import InvalidSetting
from pipeline.frozen.dataset import EpisodeRecord, cell_to_metres

SELECTIONS = ("sequential", "nearest")
AIMS = ("checkpoint", "visible")
VIEW = ("k", "selection", "aim", "aim_margin_m")
"""The settings that change only what a network is shown of its checkpoints, not the task (placement,
radii, reward): a saved network carries its own and is evaluated with them (:mod:`hmp.learning.saved`)."""
SIGHTLINE_SPACING_M = 0.5
"""Path points ``visible`` aim chooses among, this far apart: under a step at full speed (0.75 m)."""
FEATURES = 4
"""``[d, δx̃, δỹ, r_cp]``."""


@dataclass(frozen=True)
class CheckpointConfig:
    """Checkpoint settings; defaults are the paper's."""

    spacing_m: float = 15.0
    """D: arc length between checkpoints along the A* path."""
    radius_m: float = 5.0
    """r_cp: the robot is inside a checkpoint within this distance of its centre (‖p − c‖ ≤ r_cp, as the
    paper's Reward Function section says; its reward set-up writes <, which a real position never meets
    exactly)."""
    k: int = 2
    """K: checkpoints in the robot's state."""
    selection: str = "sequential"
    """Which K are fed to the network: ``sequential`` (s = m + 1, Algorithm 1) or ``nearest`` (s = the
    nearest with index > m); either way c_s … c_(s+K−1) ("Checkpoint Feature Extraction")."""
    aim: str = "checkpoint"
    """What the first of the K slots describes: ``checkpoint``, c_s itself (the paper), or ``visible``, the
    farthest point of the A* path within D + r_cp of arc before c_s that the robot can drive to in a
    straight line: c_s whenever it can, and c_s too when no point is in reach; radius 0 when it is not
    c_s. A departure: a checkpoint behind a building points the network into its wall, and the way round is
    on no other input (docs/learning.md, "Visible aim")."""
    aim_margin_m: float = 0.0
    """Under ``visible`` aim, the gap to obstacles the straight drive to the point must keep (less where the
    robot has less: half its own gap). 0 accepts a drive that grazes a corner, which leads the robot along
    walls into the stalls of docs/learning.md, "Aim margin"."""

    def __post_init__(self) -> None:
        if self.selection not in SELECTIONS:
            raise InvalidSetting("selection", f"{self.selection!r} is not one of {', '.join(SELECTIONS)}")
        if self.aim not in AIMS:
            raise InvalidSetting("aim", f"{self.aim!r} is not one of {', '.join(AIMS)}")
        for name in ("spacing_m", "radius_m"):
            if getattr(self, name) <= 0:
                raise InvalidSetting(name, f"{getattr(self, name)} must be positive")
        if self.aim_margin_m < 0:
            raise InvalidSetting("aim_margin_m", f"{self.aim_margin_m} must not be negative")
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
    path: np.ndarray
    """``(p, 2)`` metres: the A* path they lie on, the goal its last point."""
    spacing_m: float
    """D: checkpoint i lies (i + 1) D along ``path``."""

    def __len__(self) -> int:
        return len(self.centres)

    @cached_property  # read on every step: built once per episode
    def table(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres and radii with the goal appended as index ``n``, the padding entry."""
        centres = np.vstack([self.centres.reshape(-1, 2), self.goal[None]])
        radii = np.append(np.full(len(self), self.radius_m), self.goal_radius_m)
        return centres, radii

    @cached_property  # built on the first step that aims at a visible point
    def sightline(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What ``visible`` aim searches: ``(q, 2)`` path points every :data:`SIGHTLINE_SPACING_M` of arc
        (each table entry among them), and per table entry the first and last index of its window, the
        D + r_cp of arc up to it."""
        arc = arc_length(self.path)
        entries = np.append((np.arange(len(self)) + 1) * self.spacing_m, arc[-1])
        along = np.union1d(np.arange(0.0, arc[-1], SIGHTLINE_SPACING_M), entries)
        points = at_arc(self.path, arc, along)
        last = np.searchsorted(along, entries)
        first = np.searchsorted(along, entries - self.spacing_m - self.radius_m)
        return points, first, last


def path_to_metres(path: np.ndarray, height: int, resolution_m: float) -> np.ndarray:
    """``(n, 2)`` (row, col) cells as ``(n, 2)`` map-frame cell centres."""
    path = np.asarray(path)
    x, y = cell_to_metres(path[:, 0], path[:, 1], height, resolution_m)
    return np.stack([x, y], axis=-1).astype(float)


def arc_length(path_xy: np.ndarray) -> np.ndarray:
    """``(p,)`` arc length at each vertex of a polyline, 0 at its first."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path_xy, axis=0), axis=1))])


def at_arc(path_xy: np.ndarray, arc: np.ndarray, along: np.ndarray) -> np.ndarray:
    """``(m, 2)`` the points of a polyline (vertex arc lengths ``arc``) at arc lengths ``along``."""
    return np.stack([np.interp(along, arc, path_xy[:, 0]), np.interp(along, arc, path_xy[:, 1])], axis=-1)


def place_along(path_xy: np.ndarray, spacing_m: float) -> np.ndarray:
    """Points every ``spacing_m`` of arc length along a polyline, strictly before its end."""
    path_xy = np.asarray(path_xy, dtype=float)
    arc = arc_length(path_xy)
    along = np.arange(1, int(np.ceil(arc[-1] / spacing_m))) * spacing_m
    return at_arc(path_xy, arc, along[along < arc[-1]])


def for_path(path_xy: np.ndarray, config: CheckpointConfig, goal_radius_m: float) -> Checkpoints:
    """The checkpoints of a metric path whose last point is the goal."""
    path_xy = np.asarray(path_xy, dtype=float)
    centres = place_along(path_xy, config.spacing_m)
    return Checkpoints(centres, config.radius_m, path_xy[-1], goal_radius_m, path_xy, config.spacing_m)


def for_episode(episode: EpisodeRecord, config: CheckpointConfig, goal_radius_m: float) -> Checkpoints:
    """The checkpoints of a dataset episode, from its A* path."""
    grid = episode.map.occupied
    return for_path(
        path_to_metres(episode.path, grid.shape[0], episode.map.resolution_m), config, goal_radius_m
    )


@dataclass(frozen=True)
class Visit:
    """Where a robot position leaves an episode's checkpoints (Eq. R_checkpoint, Algorithm 1's V and m)."""

    entered: np.ndarray
    """``(...,)`` bool: the position lies inside a checkpoint not visited before, so R_cp is paid."""
    visited: np.ndarray
    """``(..., n)`` bool: the visited set V afterwards; a checkpoint is paid at most once."""
    last: np.ndarray
    """``(...,)`` int: m = max{i : c_i ∈ V}, −1 before any."""


def visit(checkpoints: Checkpoints, visited: np.ndarray, position: np.ndarray) -> Visit:
    """The checkpoints a robot at ``position`` (``(..., 2)``, e.g. the 81 candidates) is inside
    (‖p − c_k‖ ≤ r_cp), added to ``visited`` ``(n,)``.

    The paper's rule, at p_t only: a step that crosses a checkpoint without ending inside it pays nothing,
    and a checkpoint skipped stays unvisited (payable later) though selection moves past it with m.
    """
    position = np.asarray(position, dtype=float)
    offset = position[..., None, :] - checkpoints.centres.reshape(-1, 2)
    inside = np.einsum("...i,...i->...", offset, offset) <= checkpoints.radius_m**2
    new = inside & ~np.asarray(visited, dtype=bool)
    after = new | visited
    last = np.max(np.where(after, np.arange(len(checkpoints)), -1), axis=-1, initial=-1)
    return Visit(new.any(axis=-1), after, last)


def select(
    checkpoints: Checkpoints, last: np.ndarray | int, position: np.ndarray, config: CheckpointConfig
) -> np.ndarray:
    """Indices into :attr:`Checkpoints.table` of the K checkpoints fed to the network, c_s … c_(s+K−1),
    the goal (index ``n``) padding past the last one.

    ``sequential``: s = m + 1. ``nearest``: s = argmin over i > m of ‖c_i − p‖ (n when none is left).
    """
    position, last = np.asarray(position, dtype=float), np.asarray(last)
    n = len(checkpoints)
    shape = np.broadcast_shapes(position.shape[:-1], last.shape)
    if config.selection == "sequential":
        first = np.broadcast_to(last + 1, shape)
    else:
        distance = np.linalg.norm(position[..., None, :] - checkpoints.centres.reshape(-1, 2), axis=-1)
        distance = np.broadcast_to(np.where(np.arange(n) > last[..., None], distance, np.inf), (*shape, n))
        nearest = np.argmin(distance, axis=-1) if n else np.zeros(shape, dtype=np.int64)
        left = np.isfinite(np.take_along_axis(distance, nearest[..., None], axis=-1)[..., 0]) if n else False
        first = np.where(left, nearest, n)
    return np.minimum(first[..., None] + np.arange(config.k), n)


def targets(
    checkpoints: Checkpoints,
    selected: np.ndarray,
    position: np.ndarray,
    config: CheckpointConfig,
    field: ObstacleField,
    robot_radius_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """``(..., K, 2)`` centres and ``(..., K)`` radii of the points the K slots describe: the
    ``selected`` table entries, the first replaced under ``visible`` aim (:attr:`CheckpointConfig.aim`)."""
    centres, radii = checkpoints.table
    centres, radii = centres[selected], radii[selected]
    if config.aim == "checkpoint":
        return centres, radii
    points, first, last = checkpoints.sightline
    entry = selected[..., 0]
    starts = np.broadcast_to(np.asarray(position, dtype=float), (*entry.shape, 2))
    aimed = field.farthest_clear(
        starts, points, first[entry], last[entry], robot_radius_m, config.aim_margin_m
    )
    aimed = aimed.reshape(entry.shape)
    moved = aimed != last[entry]
    centres[..., 0, :] = np.where(moved[..., None], points[aimed], centres[..., 0, :])
    radii[..., 0] = np.where(moved, 0.0, radii[..., 0])
    return centres, radii


def features(goal: np.ndarray, centres: np.ndarray, radii: np.ndarray, position: np.ndarray) -> np.ndarray:
    """``(..., K, 4)`` ``[d, δx̃, δỹ, r]`` of the K points (:func:`targets`), robot-centric (x toward
    ``goal``)."""
    position = np.asarray(position, dtype=float)
    angle = goal_angle(position, goal)
    offset = to_robot_frame(centres, position[..., None, :], np.asarray(angle)[..., None])
    distance = np.linalg.norm(offset, axis=-1, keepdims=True)
    return np.concatenate([distance, offset, radii[..., None]], axis=-1)
