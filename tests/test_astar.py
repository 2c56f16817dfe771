"""A* is optimal: every cost equals an independent Dijkstra's on the same 8-connected graph, on random,
city-like and real Helsinki grids; paths are connected, legal and start and end where asked."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from pipeline.frozen.astar import SQRT2, astar, octile
from pipeline.recipe import load_recipe
from pipeline.semantics.colour_table import palette_lut
from pipeline.semantics.palette import PALETTES
from pipeline.stages.classify import classify_image
from pipeline.stages.occupancy import occupancy_grid
from pipeline.tileserver import build_store, render_image
from pipeline.tileserver.extracts import resolve_extract

CORNER_RULE = "a diagonal move is forbidden only when both orthogonal cells it passes between are occupied"


def grid_graph(free: np.ndarray) -> coo_matrix:
    """The 8-connected graph of ``free`` with octile costs and the corner rule, built independently."""
    h, w = free.shape
    pad = np.pad(free, 1)  # a border of obstacles
    index = np.arange(h * w).reshape(h, w)
    rows, cols, costs = [], [], []
    for dr, dc in [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)]:
        ok = free & pad[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]
        if dr and dc:  # the corner rule
            ok &= pad[1 : 1 + h, 1 + dc : 1 + dc + w] | pad[1 + dr : 1 + dr + h, 1 : 1 + w]
        rows.append(index[ok])
        cols.append((index + dr * w + dc)[ok])
        costs.append(np.full(int(ok.sum()), SQRT2 if dr and dc else 1.0))
    n = h * w
    return coo_matrix((np.concatenate(costs), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


def dijkstra_cost(free: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> float:
    w = free.shape[1]
    dist = dijkstra(grid_graph(free).tocsr(), indices=start[0] * w + start[1])
    return float(dist[goal[0] * w + goal[1]])


def check_path(free: np.ndarray, start, goal, result) -> None:
    cells = result.cells
    assert tuple(cells[0]) == start and tuple(cells[-1]) == goal
    assert free[cells[:, 0], cells[:, 1]].all()
    steps = np.diff(cells, axis=0)
    assert (np.abs(steps).max(1) == 1).all()  # 8-connected, one cell per move
    for (r, c), (dr, dc) in zip(cells[:-1], steps, strict=True):
        if dr and dc:
            assert free[r, c + dc] or free[r + dr, c], CORNER_RULE
    length = np.where(np.abs(steps).sum(1) == 2, SQRT2, 1.0).sum()
    assert length == pytest.approx(result.cost_cells, abs=1e-9)


def random_pair(free: np.ndarray, rng: np.random.Generator) -> tuple[tuple[int, int], tuple[int, int]]:
    ys, xs = np.nonzero(free)
    i, j = rng.integers(len(ys), size=2)
    return (int(ys[i]), int(xs[i])), (int(ys[j]), int(xs[j]))


def city_like(size: int, rng: np.random.Generator) -> np.ndarray:
    """Rectangular blocks of random size with streets between them, and some small obstacles."""
    free = np.ones((size, size), bool)
    y = 0
    while y < size:
        block_h = int(rng.integers(8, 30))
        x = 0
        while x < size:
            block_w = int(rng.integers(8, 30))
            if rng.random() < 0.8:
                free[y : y + block_h, x : x + block_w] = False
            x += block_w + int(rng.integers(2, 8))
        y += block_h + int(rng.integers(2, 8))
    noise = rng.random((size, size)) < 0.01
    return free & ~noise


def assert_optimal_on(free: np.ndarray, rng: np.random.Generator, searches: int) -> None:
    """Random pairs: A* finds a path exactly when Dijkstra does, at Dijkstra's cost, along a legal path."""
    for _ in range(searches):
        start, goal = random_pair(free, rng)
        result = astar(free, start, goal)
        expected = dijkstra_cost(free, start, goal)
        assert (result is None) == math.isinf(expected)
        if result is not None:
            assert result.cost_cells == pytest.approx(expected, abs=1e-6)
            check_path(free, start, goal, result)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.0, 0.45))
def test_cost_equals_dijkstra_on_random_grids(seed: int, density: float) -> None:
    rng = np.random.default_rng(seed)
    free = rng.random((int(rng.integers(5, 60)), int(rng.integers(5, 60)))) >= density
    if free.sum() < 2:
        return
    assert_optimal_on(free, rng, 1)


@pytest.mark.parametrize("seed", range(8))
def test_cost_equals_dijkstra_on_city_like_grids(seed: int) -> None:
    rng = np.random.default_rng(seed)
    assert_optimal_on(city_like(300, rng), rng, 5)


def test_cost_equals_dijkstra_on_a_real_helsinki_map() -> None:
    """A 500 x 500 crop of a real occupancy grid from the embedded renderer, inflated like the pairs stage."""
    recipe = load_recipe("helsinki")
    bbox = (2776158.8, 8437311.1, 2776457.4, 8437609.7)  # Kamppi / Esplanadi blocks, 0.15 m per pixel
    image = render_image(build_store(resolve_extract(recipe)), bbox, (2000, 2000))[..., 2::-1].copy()
    classes = classify_image(image, palette_lut(PALETTES["carto-5.7.0"], 8)).classes
    occupied = occupancy_grid(classes, recipe.occupancy.occupied_ids())
    free = ~(cv2.dilate(occupied.astype(np.uint8), np.ones((21, 21), np.uint8)) > 0)
    free = free[750:1250, 750:1250].copy()
    assert_optimal_on(free, np.random.default_rng(1), 4)


def test_corner_rule_both_sides_blocked_forbids_the_diagonal() -> None:
    free = np.array([[1, 0], [0, 1]], bool)
    assert astar(free, (0, 0), (1, 1)) is None
    one_side = np.array([[1, 1], [0, 1]], bool)
    result = astar(one_side, (0, 0), (1, 1))
    assert result is not None and result.cost_cells == pytest.approx(SQRT2)


def test_open_grid_cost_is_the_octile_distance() -> None:
    free = np.ones((200, 300), bool)
    result = astar(free, (10, 20), (150, 290))
    assert result is not None
    assert result.cost_cells == pytest.approx(octile(140, 270))
    assert result.length_m(0.1) == pytest.approx(0.1 * octile(140, 270))


def test_start_or_goal_on_an_obstacle_or_outside() -> None:
    free = np.ones((10, 10), bool)
    free[5, 5] = False
    assert astar(free, (5, 5), (0, 0)) is None
    assert astar(free, (0, 0), (0, 0)).cost_cells == 0.0  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="outside the 10 x 10 grid"):
        astar(free, (0, 0), (10, 3))


def test_workspaces_do_not_leak_between_searches() -> None:
    rng = np.random.default_rng(3)
    grids = [rng.random((40, 40)) > 0.3 for _ in range(2)]
    pairs = [random_pair(g, rng) for g in grids]
    first = [astar(g, *p) for g, p in zip(grids, pairs, strict=True)]
    second = [astar(g, *p) for g, p in zip(reversed(grids), reversed(pairs), strict=True)][::-1]
    for a, b in zip(first, second, strict=True):
        assert (a is None) == (b is None)
        if a is not None and b is not None:
            assert a.cost_cells == b.cost_cells


@pytest.mark.slow
def test_the_kernels_are_compiled_once_with_a_line_saying_so(tmp_path) -> None:
    """On a fresh numba cache the first call says it compiles (15-30 s); a later process loads them."""
    import os
    import subprocess
    import sys

    script = "from pipeline.frozen.astar import compile_kernels as c; said = []; c(said.append); print(said)"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    command = [sys.executable, "-c", script]
    runs = [subprocess.run(command, env=env, capture_output=True, text=True, check=True) for _ in range(2)]
    assert "compiling the A* kernels once" in runs[0].stdout
    assert runs[1].stdout.strip() == "[]"
