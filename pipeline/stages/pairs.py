"""Stage ``pairs``: start-goal pairs and their optimal A* paths on every kept map (paper, Sec. 4).

- **Valid cells**: a start or goal is a cell on which the robot's square footprint (``footprint_px``, 20 px =
  2 m) lies wholly in free space, inside the map. That is the free space eroded by the footprint, which is
  the same set as the complement of the obstacles inflated by the footprint (a Minkowski sum), so this one
  grid is both where starts and goals may lie and what A* searches.
- **Distance**: the goal is at least ``min_distance_fraction`` (0.75) of the map's larger side from the
  start, in a straight line.
- **Cheap rejection**: start and goal must lie in one 8-connected component of that grid before any search.
- **Path**: optimal 8-connected A* with octile costs (:mod:`pipeline.frozen.astar`).

Up to ``max_per_map`` pairs are drawn from ``max_attempts`` random starts; a map with fewer than
``min_per_map`` is dropped, with the reason recorded. Randomness comes from the recipe's seed and the map id
only, so every backend and worker count gives the same pairs.
"""

from __future__ import annotations

import hashlib
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from pipeline.base import atomic
from pipeline.base.images import read_json, read_occupancy
from pipeline.frozen.astar import astar, compile_kernels
from pipeline.jobs.stage import Stage, StageContext
from pipeline.recipe import Recipe
from pipeline.recipe.settings import PairsSettings
from pipeline.stages.filter import FilterStage
from pipeline.stages.occupancy import OccupancyStage

NO_FREE_CELL = "no cell where the footprint fits in free space"
NO_FAR_PAIR = "no two valid cells far enough apart in one connected free region"
NO_PATH = "no pair found a path within the attempts"


@dataclass(frozen=True)
class Episode:
    """One start-goal pair on a map, with its optimal path (cells are ``(row, col)``)."""

    start: tuple[int, int]
    goal: tuple[int, int]
    path: np.ndarray
    path_cells: float
    """Path length in cells (octile)."""


def footprint_free(occupied: np.ndarray, footprint_px: int) -> np.ndarray:
    """Cells whose centred ``footprint_px`` square lies wholly in free space inside the map.

    For an even footprint the square covers rows ``r - n/2 .. r + n/2 - 1`` (OpenCV's default anchor).
    """
    kernel = np.ones((footprint_px, footprint_px), np.uint8)
    free = (~occupied).astype(np.uint8)
    return cv2.erode(free, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


def map_rng(seed: int, map_id: str) -> np.random.Generator:
    """The random stream of one map: from the recipe's seed and the map's id, nothing else."""
    digest = hashlib.sha256(map_id.encode()).digest()
    return np.random.default_rng([seed, int.from_bytes(digest[:8], "little")])


def sample_episodes(
    occupied: np.ndarray, settings: PairsSettings, rng: np.random.Generator
) -> tuple[list[Episode], str]:
    """Up to ``max_per_map`` episodes on one map, and the reason when there are fewer than ``min_per_map``."""
    free = footprint_free(occupied, settings.footprint_px)
    rows, cols = np.nonzero(free)
    if len(rows) == 0:
        return [], NO_FREE_CELL
    _, labels = cv2.connectedComponents(free.astype(np.uint8), connectivity=8)
    component = labels[rows, cols]
    min_distance = settings.min_distance_fraction * max(occupied.shape)
    episodes: list[Episode] = []
    far_pair_seen = False
    for _ in range(settings.max_attempts):
        if len(episodes) == settings.max_per_map:
            break
        s = int(rng.integers(len(rows)))
        far = np.hypot(rows - rows[s], cols - cols[s]) >= min_distance
        candidates = np.flatnonzero(far & (component == component[s]))
        if len(candidates) == 0:
            continue
        far_pair_seen = True
        g = int(candidates[rng.integers(len(candidates))])
        start, goal = (int(rows[s]), int(cols[s])), (int(rows[g]), int(cols[g]))
        if any(e.start == start and e.goal == goal for e in episodes):
            continue
        result = astar(free, start, goal)
        if result is not None:
            episodes.append(Episode(start, goal, result.cells, result.cost_cells))
    if len(episodes) >= settings.min_per_map:
        return episodes, ""
    return episodes, NO_PATH if far_pair_seen else NO_FAR_PAIR


class PairsStage(Stage):
    """One item per kept map: ``pairs/<id>.npz`` (starts, goals, paths) and ``pairs/<id>.json``."""

    name = "pairs"
    upstream = (FilterStage.name,)

    def settings(self, recipe: Recipe) -> dict[str, Any]:
        p = recipe.pairs
        return {
            "seed": recipe.seed,
            "min_per_map": p.min_per_map,
            "max_per_map": p.max_per_map,
            "footprint_px": p.footprint_px,
            "min_distance_fraction": p.min_distance_fraction,
            "max_attempts": p.max_attempts,
        }

    @contextmanager
    def environment(self, ctx: StageContext) -> Iterator[None]:
        """The A* kernels compiled here, once, before the workers start (:func:`compile_kernels`)."""
        compile_kernels(lambda line: tqdm.write(f"{self.name:>10}: {line}", file=sys.stderr))
        yield None

    def items(self, ctx: StageContext) -> dict[str, Any]:
        decisions = ctx.stage_dir(FilterStage.name)
        kept = [
            m
            for m in sorted(ctx.upstream_done[FilterStage.name])
            if read_json(decisions / f"{m}.json")["kept"]
        ]
        return dict.fromkeys(kept)

    def run_item(self, ctx: StageContext, env: Any, item: str, payload: Any) -> list[Path]:
        grids = ctx.stage_dir(OccupancyStage.name)
        occupied = read_occupancy(grids / f"{item}.png")
        resolution_m = read_json(grids / f"{item}.json")["resolution_m"]
        episodes, reason = sample_episodes(occupied, ctx.recipe.pairs, map_rng(ctx.recipe.seed, item))
        if reason:
            episodes = []
        out = ctx.stage_dir(self.name)
        arrays = out / f"{item}.npz"
        with atomic.atomic_path(arrays) as tmp, open(tmp, "wb") as handle:
            np.savez(
                handle,
                starts=np.array([e.start for e in episodes], np.int32).reshape(-1, 2),
                goals=np.array([e.goal for e in episodes], np.int32).reshape(-1, 2),
                path_offsets=np.cumsum([0] + [len(e.path) for e in episodes]).astype(np.int64),
                paths=np.concatenate([e.path for e in episodes]) if episodes else np.zeros((0, 2), np.int32),
                path_cells=np.array([e.path_cells for e in episodes], np.float64),
            )
        sidecar = {
            "map": item,
            "episodes": len(episodes),
            "dropped_reason": reason,
            "resolution_m": resolution_m,
            "path_length_m": [e.path_cells * resolution_m for e in episodes],
            "euclidean_m": [float(np.hypot(*np.subtract(e.goal, e.start))) * resolution_m for e in episodes],
        }
        atomic.write_json(out / f"{item}.json", sidecar)
        return [arrays, out / f"{item}.json"]


def load_episodes(pairs_dir: Path, map_id: str) -> list[Episode]:
    """The episodes the stage wrote for one map."""
    with np.load(pairs_dir / f"{map_id}.npz") as data:
        starts, goals, offsets, paths, lengths = (
            data[k] for k in ("starts", "goals", "path_offsets", "paths", "path_cells")
        )
    return [
        Episode(
            (int(starts[i, 0]), int(starts[i, 1])),
            (int(goals[i, 0]), int(goals[i, 1])),
            paths[offsets[i] : offsets[i + 1]],
            float(lengths[i]),
        )
        for i in range(len(starts))
    ]
