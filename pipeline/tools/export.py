"""``python -m pipeline export movingai``: a city's maps and episodes in the MovingAI grid-benchmark format.

Grid-pathfinding research benchmarks planners on the MovingAI maps and scenarios (Sturtevant, "Benchmarks for
Grid-Based Pathfinding", 2012). This writes every map of a dataset as a ``.map`` (``type octile``; ``.``
free, ``@`` occupied; row 0 the northern edge, as in the shards) and its episodes as a ``.scen`` beside it
(``version 1``; bucket, map, width, height, start x y, goal x y, optimal length; x is the column, y the
row), so that real city maps can be used as they use theirs.

- The default grid is the one the episodes were planned on: the obstacles inflated by the robot's footprint
  (``pairs.footprint_px``), where starts, goals and the shards' A* paths live; the optimal lengths are the
  shards' own. ``raw`` writes the occupancy as it is, and the lengths are searched again on it.
- The move rule is this project's A*'s (``pipeline.frozen.astar``): octile costs, and a diagonal move is
  refused only when both cells it passes between are occupied. MovingAI's scenarios refuse one as well; on the
  inflated grid this differs only at convex corners, and the README written beside the files says so.
- Buckets are ``floor(length / 4)``, as in MovingAI's scenarios.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline.base import atomic
from pipeline.base.errors import PipelineError
from pipeline.frozen.astar import astar
from pipeline.frozen.dataset import Dataset, EpisodeRecord
from pipeline.stages.pairs import footprint_free

README = """# {city} in the MovingAI format

Exported from {shards} by `python -m pipeline export movingai` ({grid}). One `.map` per map
(`type octile`, `.` free, `@` occupied, row 0 the northern edge) and a `.scen` per map (`version 1`: bucket,
map, width, height, start x, start y, goal x, goal y, optimal length; x is the column, y the row).

Move rule of the optimal lengths: octile costs (1 orthogonal, sqrt 2 diagonal); a diagonal move is refused
only when both cells it passes between are occupied. MovingAI's own scenarios refuse it when either is, so
a planner with that rule may find paths up to a few cells longer at convex corners.

Map data (c) OpenStreetMap contributors, ODbL 1.0 (https://www.openstreetmap.org/copyright).
"""


def map_text(free: np.ndarray) -> str:
    """A MovingAI ``.map`` of a grid (True = passable)."""
    height, width = free.shape
    rows = np.where(free, ord("."), ord("@")).astype(np.uint8)
    body = "\n".join(row.tobytes().decode() for row in rows)
    return f"type octile\nheight {height}\nwidth {width}\nmap\n{body}\n"


def scenario_lines(map_name: str, shape: tuple[int, int], rows: list[tuple[EpisodeRecord, float]]) -> str:
    """A MovingAI ``.scen`` of episodes with their optimal lengths in cells."""
    height, width = shape
    lines = ["version 1"]
    for episode, length in rows:
        (sr, sc), (gr, gc) = episode.start, episode.goal
        lines.append(
            f"{math.floor(length / 4)}\t{map_name}\t{width}\t{height}\t{sc}\t{sr}\t{gc}\t{gr}\t{length:.8f}"
        )
    return "\n".join(lines) + "\n"


def export_movingai(shards: Path, out: Path, raw: bool = False, progress: bool = True) -> list[Path]:
    """Write ``out/<map>.map`` and ``out/<map>.map.scen`` for every map of the dataset in ``shards`` (and a
    README); returns the files written. ``raw``: the occupancy without the footprint's inflation."""
    if not (shards / "manifest.json").exists():
        raise PipelineError(f"{shards} holds no dataset (no manifest.json); run the pipeline first")
    dataset = Dataset([shards])
    manifest = dataset.manifests[0]
    footprint = int(manifest["settings"]["pairs"]["footprint_px"])
    written = []
    maps = manifest["counts"]["maps"]
    for episodes in tqdm(
        dataset.episodes_by_map(), total=maps, desc="movingai", unit="map", disable=not progress
    ):
        record = episodes[0].map
        free = ~record.occupied if raw else footprint_free(record.occupied, footprint)
        name = record.map_id.replace("/", "_")
        rows = []
        for episode in episodes:
            if raw:
                found = astar(free, episode.start, episode.goal)
                assert found is not None, "the inflated grid's path is a path on the raw grid"
                length = found.cost_cells
            else:
                length = episode.path_length_m / record.resolution_m
            rows.append((episode, length))
        files = {
            f"{name}.map": map_text(free),
            f"{name}.map.scen": scenario_lines(f"{name}.map", free.shape, rows),
        }
        for file, text in files.items():
            atomic.write_bytes(out / file, text.encode())
            written.append(out / file)
    grid = "the occupancy as it is" if raw else f"obstacles inflated by the {footprint} px robot footprint"
    atomic.write_bytes(
        out / "README.md", README.format(city=manifest["city"], shards=shards, grid=grid).encode()
    )
    return [*written, out / "README.md"]
