"""Optimal 8-connected grid A*: octile costs, a consistent heuristic, jump point search, compiled with numba.

Diagonal moves may not squeeze between two occupied cells; every cost is checked against an independent
Dijkstra in the tests. The corner rule, the pruning and the reused workspace: ``docs/pipeline.md``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np

SQRT2 = math.sqrt(2.0)
_DR = np.array([-1, 1, 0, 0, -1, -1, 1, 1], np.int64)
_DC = np.array([0, 0, -1, 1, -1, 1, -1, 1], np.int64)


@dataclass(frozen=True)
class PathResult:
    """An optimal path: cells ``(row, col)`` from start to goal, and its cost."""

    cells: np.ndarray
    """``(n, 2)`` int32, start first, goal last."""
    cost_cells: float
    """Length in cells (1 per orthogonal move, √2 per diagonal one)."""

    def length_m(self, resolution_m: float) -> float:
        """Length in metres on a grid of ``resolution_m`` per cell."""
        return self.cost_cells * resolution_m


@dataclass
class _Workspace:
    shape: tuple[int, int]
    g: np.ndarray = field(init=False)
    parent: np.ndarray = field(init=False)
    seen: np.ndarray = field(init=False)
    closed: np.ndarray = field(init=False)
    stamp: int = 0

    def __post_init__(self) -> None:
        n = self.shape[0] * self.shape[1]
        self.g = np.empty(n, np.float64)
        self.parent = np.empty(n, np.int32)
        self.seen = np.zeros(n, np.int32)
        self.closed = np.zeros(n, np.int32)


_workspaces: dict[tuple[int, int], _Workspace] = {}


def astar(free: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> PathResult | None:
    """The optimal path from ``start`` to ``goal`` over the True cells of ``free``, or None if none exists."""
    if free.ndim != 2:
        raise ValueError(f"expected a 2-D grid, got shape {free.shape}")
    h, w = free.shape
    for name, (r, c) in (("start", start), ("goal", goal)):
        if not (0 <= r < h and 0 <= c < w):
            raise ValueError(f"{name} {(r, c)} is outside the {h} x {w} grid")
    grid = np.ascontiguousarray(free, dtype=np.bool_)
    if not (grid[start] and grid[goal]):
        return None
    ws = _workspaces.get((h, w))
    if ws is None:
        ws = _workspaces.setdefault((h, w), _Workspace((h, w)))
    ws.stamp += 1
    if ws.stamp == np.iinfo(np.int32).max:  # stamps wrapped: start the bookkeeping afresh
        ws.seen[:] = 0
        ws.closed[:] = 0
        ws.stamp = 1
    cost = _search(grid, start[0], start[1], goal[0], goal[1], ws.g, ws.parent, ws.seen, ws.closed, ws.stamp)
    if cost < 0:
        return None
    return PathResult(_trace(ws.parent, start[0] * w + start[1], goal[0] * w + goal[1], w), cost)


def kernels_cached() -> bool:
    """Whether numba's cache holds the search kernel: its index file under ``NUMBA_CACHE_DIR`` if that is
    set, else beside this module (``__pycache__``), where numba looks first for ``cache=True``."""
    place = Path(os.environ.get("NUMBA_CACHE_DIR") or Path(__file__).parent / "__pycache__")
    return place.is_dir() and next(place.rglob("astar._search-*.nbi"), None) is not None


def compile_kernels(say: Callable[[str], None] | None = None) -> None:
    """Compile the kernels, or load them from numba's cache, by one search on a tiny grid: run before a pool
    starts, its workers load them (~1 s) instead of each compiling them in silence (15-30 s on a fresh
    machine). ``say`` is told first when they must be compiled."""
    if say is not None and not kernels_cached():
        say("compiling the A* kernels once (numba, 15-30 s; cached for every later run)")
    astar(np.ones((3, 3), np.bool_), (0, 0), (2, 2))


def octile(dr: int, dc: int) -> float:
    """Octile distance in cells: the heuristic, and the exact cost on an empty grid."""
    a, b = abs(dr), abs(dc)
    return max(a, b) + (SQRT2 - 1.0) * min(a, b)


@numba.njit(cache=True, inline="always")
def _octile(r: int, c: int, gr: int, gc: int) -> float:
    a = abs(r - gr)
    b = abs(c - gc)
    return max(a, b) + (SQRT2 - 1.0) * min(a, b)


@numba.njit(cache=True, inline="always")
def _less(f: np.ndarray, hh: np.ndarray, i: int, j: int) -> bool:
    return f[i] < f[j] or (f[i] == f[j] and hh[i] < hh[j])


@numba.njit(cache=True, inline="always")
def _swap(heap_f, heap_h, heap_n, i, j) -> None:
    heap_f[i], heap_f[j] = heap_f[j], heap_f[i]
    heap_h[i], heap_h[j] = heap_h[j], heap_h[i]
    heap_n[i], heap_n[j] = heap_n[j], heap_n[i]


@numba.njit(cache=True, inline="always")
def _open(free, r, c) -> bool:
    return 0 <= r < free.shape[0] and 0 <= c < free.shape[1] and free[r, c]


@numba.njit(cache=True)
def _scan(free, r, c, dr, dc, gr, gc):
    """Step straight from ``(r, c)`` in direction ``(dr, dc)`` to the next jump point (the goal, or a cell
    with a forced neighbour); ``(-1, -1)`` if the run hits an obstacle first."""
    while _open(free, r, c):
        if r == gr and c == gc:
            return r, c
        if dc != 0:
            if (_open(free, r + 1, c + dc) and not _open(free, r + 1, c)) or (
                _open(free, r - 1, c + dc) and not _open(free, r - 1, c)
            ):
                return r, c
        elif (_open(free, r + dr, c + 1) and not _open(free, r, c + 1)) or (
            _open(free, r + dr, c - 1) and not _open(free, r, c - 1)
        ):
            return r, c
        r += dr
        c += dc
    return -1, -1


@numba.njit(cache=True)
def _jump(free, r, c, dr, dc, gr, gc):
    """The next jump point from ``(r, c)`` in direction ``(dr, dc)``, or ``(-1, -1)``: Harabor & Grastien's
    rules, for diagonal moves allowed past at most one occupied orthogonal cell. (Written without
    recursion: numba's on-disk cache mishandles recursive functions.)"""
    if dr == 0 or dc == 0:
        return _scan(free, r, c, dr, dc, gr, gc)
    while _open(free, r, c):
        if r == gr and c == gc:
            return r, c
        if (_open(free, r + dr, c - dc) and not _open(free, r, c - dc)) or (
            _open(free, r - dr, c + dc) and not _open(free, r - dr, c)
        ):
            return r, c
        # A diagonal run stops where a straight run from it would find a jump point.
        if _scan(free, r, c + dc, 0, dc, gr, gc)[0] >= 0 or _scan(free, r + dr, c, dr, 0, gr, gc)[0] >= 0:
            return r, c
        if not (_open(free, r, c + dc) or _open(free, r + dr, c)):
            return -1, -1  # the corner rule
        r += dr
        c += dc
    return -1, -1


@numba.njit(cache=True)
def _successor_directions(free, r, c, dr, dc, out):
    """The pruned neighbour directions of ``(r, c)`` reached moving ``(dr, dc)``; all 8 at the start."""
    n = 0
    if dr == 0 and dc == 0:
        for k in range(8):
            ar, ac = _DR[k], _DC[k]
            if k >= 4 and not (_open(free, r, c + ac) or _open(free, r + ar, c)):
                continue
            out[n, 0], out[n, 1] = ar, ac
            n += 1
        return n
    if dr != 0 and dc != 0:
        vertical, horizontal = _open(free, r + dr, c), _open(free, r, c + dc)
        if vertical:
            out[n, 0], out[n, 1] = dr, 0
            n += 1
        if horizontal:
            out[n, 0], out[n, 1] = 0, dc
            n += 1
        if vertical or horizontal:
            out[n, 0], out[n, 1] = dr, dc
            n += 1
        if vertical and not _open(free, r, c - dc):
            out[n, 0], out[n, 1] = dr, -dc
            n += 1
        if horizontal and not _open(free, r - dr, c):
            out[n, 0], out[n, 1] = -dr, dc
            n += 1
    elif dc != 0:
        if _open(free, r, c + dc):
            out[n, 0], out[n, 1] = 0, dc
            n += 1
            if not _open(free, r + 1, c):
                out[n, 0], out[n, 1] = 1, dc
                n += 1
            if not _open(free, r - 1, c):
                out[n, 0], out[n, 1] = -1, dc
                n += 1
    else:
        if _open(free, r + dr, c):
            out[n, 0], out[n, 1] = dr, 0
            n += 1
            if not _open(free, r, c + 1):
                out[n, 0], out[n, 1] = dr, 1
                n += 1
            if not _open(free, r, c - 1):
                out[n, 0], out[n, 1] = dr, -1
                n += 1
    return n


@numba.njit(cache=True)
def _search(free, sr, sc, gr, gc, g, parent, seen, closed, stamp) -> float:
    """A* over jump points (jump point search): optimal on uniform-cost grids, and it touches the open
    list only at the few cells where the optimal path may turn."""
    w = free.shape[1]
    cap = 1 << 12
    heap_f = np.empty(cap, np.float64)
    heap_h = np.empty(cap, np.float64)
    heap_n = np.empty(cap, np.int64)
    directions = np.empty((8, 2), np.int64)
    start = sr * w + sc
    goal = gr * w + gc
    g[start] = 0.0
    parent[start] = -1
    seen[start] = stamp
    heap_f[0] = _octile(sr, sc, gr, gc)
    heap_h[0] = heap_f[0]
    heap_n[0] = start
    size = 1
    while size > 0:
        node = heap_n[0]
        # pop: move the last entry to the root and sift it down
        size -= 1
        heap_f[0] = heap_f[size]
        heap_h[0] = heap_h[size]
        heap_n[0] = heap_n[size]
        i = 0
        while True:
            left = 2 * i + 1
            if left >= size:
                break
            child = left
            if left + 1 < size and _less(heap_f, heap_h, left + 1, left):
                child = left + 1
            if _less(heap_f, heap_h, child, i):
                _swap(heap_f, heap_h, heap_n, i, child)
                i = child
            else:
                break
        if closed[node] == stamp:
            continue  # a stale duplicate
        closed[node] = stamp
        if node == goal:
            return g[goal]
        r = node // w
        c = node - r * w
        dr = dc = 0
        if parent[node] >= 0:
            pr = parent[node] // w
            pc = parent[node] - pr * w
            dr = (r > pr) - (r < pr)
            dc = (c > pc) - (c < pc)
        for k in range(_successor_directions(free, r, c, dr, dc, directions)):
            jr, jc = _jump(
                free, r + directions[k, 0], c + directions[k, 1], directions[k, 0], directions[k, 1], gr, gc
            )
            if jr < 0:
                continue
            nxt = jr * w + jc
            if closed[nxt] == stamp:
                continue
            cand = g[node] + _octile(r, c, jr, jc)  # a straight or diagonal run costs its octile distance
            if seen[nxt] == stamp and cand >= g[nxt]:
                continue
            seen[nxt] = stamp
            g[nxt] = cand
            parent[nxt] = node
            hv = _octile(jr, jc, gr, gc)
            if size == cap:
                cap *= 2
                heap_f = _grow(heap_f, cap)
                heap_h = _grow(heap_h, cap)
                heap_n = _grow(heap_n, cap)
            # push and sift up
            j = size
            heap_f[j] = cand + hv
            heap_h[j] = hv
            heap_n[j] = nxt
            size += 1
            while j > 0:
                up = (j - 1) // 2
                if _less(heap_f, heap_h, j, up):
                    _swap(heap_f, heap_h, heap_n, j, up)
                    j = up
                else:
                    break
    return -1.0


@numba.njit(cache=True)
def _grow(array, cap):
    bigger = np.empty(cap, array.dtype)
    bigger[: len(array)] = array
    return bigger


@numba.njit(cache=True)
def _trace(parent, start, goal, w):
    """The cells of the path: every run between two jump points is straight or diagonal, so it is walked
    cell by cell."""
    n = 1
    node = goal
    while node != start:
        prev = parent[node]
        n += max(abs(node // w - prev // w), abs(node % w - prev % w))
        node = prev
    cells = np.empty((n, 2), np.int32)
    i = n - 1
    node = goal
    cells[i, 0], cells[i, 1] = node // w, node % w
    while node != start:
        prev = parent[node]
        r, c = node // w, node % w
        dr = (prev // w > r) - (prev // w < r)
        dc = (prev % w > c) - (prev % w < c)
        while r != prev // w or c != prev % w:
            r += dr
            c += dc
            i -= 1
            cells[i, 0], cells[i, 1] = r, c
        node = prev
    return cells
