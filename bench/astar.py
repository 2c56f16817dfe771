"""A* speed on real 2000 x 2000 Helsinki maps, against pyastar2d and scikit-image's MCP_Geometric.

Searches run on the grid the pairs stage searches (free cells where the 20 px footprint fits), for
start-goal pairs at least 1500 px apart drawn with a fixed seed, all three planners on the same pairs in
the same run. Reported: median ms per search, ratios, and path length relative to ours (pyastar2d charges
every move the entered cell's weight, diagonals included, so its paths are longer than optimal).

Needs ``make dataset CITY=helsinki`` first (it reads ``data/helsinki/occupancy/``).
Usage: ``.venv/bin/python bench/astar.py [--pairs 30]``
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pyastar2d
from skimage.graph import MCP_Geometric

from pipeline.base.images import read_occupancy
from pipeline.frozen.astar import astar
from pipeline.stages.pairs import footprint_free

MIN_APART_PX = 1500


def path_cost(cells: np.ndarray) -> float:
    steps = np.abs(np.diff(cells, axis=0)).sum(1)
    return float(np.where(steps == 2, np.sqrt(2), 1.0).sum())


def draw_pairs(free: np.ndarray, n: int, rng: np.random.Generator) -> list[tuple[tuple[int, int], ...]]:
    rows, cols = np.nonzero(free)
    pairs = []
    for _ in range(50 * n):
        i, j = rng.integers(len(rows), size=2)
        if np.hypot(rows[i] - rows[j], cols[i] - cols[j]) >= MIN_APART_PX:
            pairs.append(((int(rows[i]), int(cols[i])), (int(rows[j]), int(cols[j]))))
            if len(pairs) == n:
                break
    return pairs


def mcp_search(free: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> list:
    """scikit-image's minimum-cost path: optimal, but a Dijkstra over every cell it reaches."""
    graph = MCP_Geometric(np.where(free, 1.0, np.inf))
    graph.find_costs([start], [goal])
    return graph.traceback(goal)


def timed(fn, *args):
    start = time.perf_counter()
    result = fn(*args)
    return time.perf_counter() - start, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=30)
    parser.add_argument("--maps", type=Path, default=Path("data/helsinki/occupancy"))
    args = parser.parse_args()
    grids = [footprint_free(read_occupancy(p), 20) for p in sorted(args.maps.glob("*.png"))]
    if not grids:
        raise SystemExit(f"no occupancy maps in {args.maps}: run `make dataset CITY=helsinki` first")
    rng = np.random.default_rng(0)
    astar(grids[0], *draw_pairs(grids[0], 1, rng)[0])  # compile (numba caches it on disk too)

    ours, theirs, mcp, longer = [], [], [], []
    searched = 0
    while searched < args.pairs:
        free = grids[searched % len(grids)]
        weights = np.where(free, 1.0, np.inf).astype(np.float32)
        for start, goal in draw_pairs(free, 1, rng):
            t_ours, result = timed(astar, free, start, goal)
            if result is None:
                continue  # different free regions: no planner has a path
            t_theirs, path = timed(pyastar2d.astar_path, weights, start, goal, True)
            t_mcp, _ = timed(mcp_search, free, start, goal)
            ours.append(t_ours)
            theirs.append(t_theirs)
            mcp.append(t_mcp)
            longer.append(path_cost(path) / result.cost_cells - 1)
            searched += 1
    ms = {
        name: 1000 * float(np.median(t)) for name, t in (("ours", ours), ("pyastar2d", theirs), ("mcp", mcp))
    }
    print(
        f"{searched} searches on {len(grids)} Helsinki maps (2000 x 2000, footprint-free), >= 1500 px apart"
    )
    print(f"{'planner':<30}{'median ms':>10}{'x ours':>9}")
    print(f"{'pipeline.frozen.astar (JPS, numba)':<30}{ms['ours']:>10.2f}{1.0:>9.2f}")
    print(f"{'pyastar2d':<30}{ms['pyastar2d']:>10.2f}{ms['pyastar2d'] / ms['ours']:>9.2f}")
    print(f"{'skimage MCP_Geometric':<30}{ms['mcp']:>10.2f}{ms['mcp'] / ms['ours']:>9.2f}")
    print(
        f"pyastar2d paths are {100 * np.median(longer):.1f} % longer (median, max {100 * max(longer):.1f} %)"
    )


if __name__ == "__main__":
    main()
