"""Check a built city's shards episode by episode, beyond what opening them checks (the manifest's hashes).

For every episode: the path runs from start to goal, is 8-connected and obeys the corner rule, keeps the
footprint clear of obstacles along its whole length, is as long as its ``path_length_m``, and joins points at
least ``min_distance_fraction`` of the map's side apart; and its cost equals an independent Dijkstra's on the
footprint-free grid (the graph of ``tests/test_astar.py``; ``--dijkstra N`` checks N episodes, all by
default). Used for the six cities from real extracts (bench/RESULTS.md).

Usage: ``PYTHONPATH=. .venv/bin/python bench/check_shards.py CITY [CITY ...] [--dijkstra N]``
"""

from __future__ import annotations

import argparse
import math
import time
from collections import Counter

import numpy as np

from pipeline.base import environment
from pipeline.frozen.astar import SQRT2
from pipeline.frozen.dataset import Dataset, EpisodeRecord
from pipeline.recipe import load_recipe
from pipeline.stages.pairs import footprint_free
from tests.test_astar import dijkstra_cost


def path_cost_cells(episode: EpisodeRecord, free: np.ndarray) -> float:
    """The path's length in cells, once it is known to be a legal 8-connected path on ``free``."""
    path = episode.path
    assert tuple(path[0]) == episode.start and tuple(path[-1]) == episode.goal, episode.episode_id
    assert free[path[:, 0], path[:, 1]].all(), f"{episode.episode_id}: the footprint touches an obstacle"
    steps = np.diff(path, axis=0)
    assert (np.abs(steps).max(1) == 1).all(), f"{episode.episode_id}: not one cell per move"
    for (r, c), (dr, dc) in zip(path[:-1], steps, strict=True):
        if dr and dc:
            assert free[r, c + dc] or free[r + dr, c], f"{episode.episode_id}: the corner rule"
    return float(np.where(np.abs(steps).sum(1) == 2, SQRT2, 1.0).sum())


def check_city(city: str, dijkstra: int | None) -> str:
    """Check every episode of ``city``; a line saying what was checked."""
    started = time.perf_counter()
    recipe = load_recipe(city)
    root = environment.data_dir() / recipe.name
    dataset = Dataset([root / "shards"], splits=root / "splits" / "splits.parquet")
    episodes = list(dataset.episodes())
    limit = len(episodes) if dijkstra is None else min(dijkstra, len(episodes))
    chosen = set(np.random.default_rng(0).choice(len(episodes), size=limit, replace=False).tolist())
    for i, episode in enumerate(episodes):
        free = footprint_free(episode.map.occupied, recipe.pairs.footprint_px)
        cells = path_cost_cells(episode, free)
        assert math.isclose(cells * episode.map.resolution_m, episode.path_length_m, abs_tol=1e-6)
        side_m = max(episode.map.occupied.shape) * episode.map.resolution_m
        assert episode.euclidean_m >= recipe.pairs.min_distance_fraction * side_m - 1e-9
        if i in chosen:
            expected = dijkstra_cost(free, episode.start, episode.goal)
            assert math.isclose(expected, cells, abs_tol=1e-6), (episode.episode_id, expected, cells)
    splits = dict(Counter(e.split for e in episodes))
    maps = len({e.map.map_id for e in episodes})
    return (
        f"{city}: {maps} maps, {len(episodes)} episodes {splits}: paths, footprint and distances OK on all, "
        f"A* == Dijkstra on {limit}; {time.perf_counter() - started:.0f} s"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cities", nargs="+")
    parser.add_argument("--dijkstra", type=int, default=None, help="episodes checked against Dijkstra")
    args = parser.parse_args()
    for city in args.cities:
        print(check_city(city, args.dijkstra), flush=True)


if __name__ == "__main__":
    main()
