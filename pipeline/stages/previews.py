"""Stage ``previews``: pictures for people, which nothing downstream reads.

Per map, snapshot | semantic classes with a legend | occupancy side by side as one PNG; per city, a
contact sheet of its snapshots laid out as on the map (``python -m pipeline preview``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.base import atomic
from pipeline.base.errors import StageError
from pipeline.base.images import read_occupancy, read_png, write_png
from pipeline.frozen.dataset import EpisodeRecord
from pipeline.jobs.stage import Stage, StageContext
from pipeline.recipe import Recipe
from pipeline.semantics.palette import SemanticClass
from pipeline.stages.classify import ClassifyStage
from pipeline.stages.fetch import FetchStage
from pipeline.stages.occupancy import OccupancyStage

GAP_PX = 2


def snapshot_mosaic(fetch_dir: Path, cell_px: int = 256) -> np.ndarray:
    """Every snapshot in ``fetch_dir``, shrunk to ``cell_px``, at its grid row and column (north up)."""
    sidecars = sorted(fetch_dir.glob("*.json"))
    if not sidecars:
        raise StageError(f"no snapshots in {fetch_dir}; run the fetch stage first")
    cells = {}
    for sidecar in sidecars:
        viewpoint = json.loads(sidecar.read_text())["viewpoint"]  # r<row>c<col>
        row, col = (int(part) for part in viewpoint[1:].split("c"))
        image = cv2.imread(str(sidecar.with_suffix(".png")), cv2.IMREAD_COLOR)
        if image is not None:
            cells[row, col] = cv2.resize(image, (cell_px, cell_px), interpolation=cv2.INTER_AREA)
    n_rows = 1 + max(r for r, _ in cells)
    n_cols = 1 + max(c for _, c in cells)
    step = cell_px + GAP_PX
    mosaic = np.full((n_rows * step - GAP_PX, n_cols * step - GAP_PX, 3), 255, np.uint8)
    for (row, col), image in cells.items():
        top = (n_rows - 1 - row) * step  # row 0 is the southernmost
        mosaic[top : top + cell_px, col * step : col * step + cell_px] = image
        label(mosaic, f"r{row:04d}c{col:04d}", (col * step + 3, top + 3), max(0.3, cell_px / 640))
    return mosaic


def label(image: np.ndarray, text: str, corner: tuple[int, int], scale: float) -> None:
    """``text`` in black on a white box whose top-left corner is ``corner`` (x, y), in place: readable on
    any map."""
    (width, height), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x, y = corner
    cv2.rectangle(image, (x, y), (x + width + 4, y + height + base + 4), (255, 255, 255), -1)
    cv2.putText(image, text, (x + 2, y + height + 2), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1,
                cv2.LINE_AA)  # fmt: skip


def write_preview(city_dir: Path, out: Path | None = None, cell_px: int = 256) -> Path:
    """Write the contact sheet as PNG (default ``data/<city>/preview.png``) and return its path."""
    out = out or city_dir / "preview.png"
    ok, png = cv2.imencode(".png", snapshot_mosaic(city_dir / "fetch", cell_px))
    if not ok:
        raise StageError("OpenCV could not encode the preview")
    atomic.write_bytes(out, png.tobytes())
    return out


# Distinct display colours (BGR) per class, for people; the map's own carto colours are too alike to read.
DISPLAY_COLOURS_RGB: dict[SemanticClass, tuple[int, int, int]] = {
    SemanticClass.RESIDENTIAL: (190, 190, 190),
    SemanticClass.GREENFIELD: (230, 220, 120),
    SemanticClass.INDUSTRIAL: (200, 120, 200),
    SemanticClass.SCHOOL_UNIVERSITY_HOSPITAL: (255, 240, 60),
    SemanticClass.ALLOTMENTS: (150, 110, 60),
    SemanticClass.PARKING: (120, 120, 255),
    SemanticClass.BROWNFIELD: (140, 100, 80),
    SemanticClass.PARK: (120, 230, 120),
    SemanticClass.FOREST: (20, 120, 40),
    SemanticClass.ROAD: (255, 255, 255),
    SemanticClass.COMMERCIAL: (255, 150, 150),
    SemanticClass.GRASS_MEADOW: (170, 210, 60),
    SemanticClass.SPORTS_PITCH: (0, 200, 170),
    SemanticClass.WATER: (40, 110, 230),
    SemanticClass.BUILDING: (200, 60, 40),
}
PANEL_PX = 640
LEGEND_PX = 300
FRAME_BGR = (128, 128, 128)
"""The 1 px frame round every panel, so that a map's white free space does not run into the page."""


def class_colour_image(classes: np.ndarray) -> np.ndarray:
    """A class raster painted in the display colours (BGR)."""
    table = np.zeros((256, 3), np.uint8)
    for cls, (r, g, b) in DISPLAY_COLOURS_RGB.items():
        table[cls] = (b, g, r)
    return table[classes]


def _panel(image: np.ndarray, title: str) -> np.ndarray:
    interpolation = cv2.INTER_AREA if image.shape[0] > PANEL_PX else cv2.INTER_NEAREST
    panel = cv2.resize(image, (PANEL_PX, PANEL_PX), interpolation=interpolation)
    if panel.ndim == 2:
        panel = cv2.cvtColor(panel, cv2.COLOR_GRAY2BGR)
    cv2.rectangle(panel, (0, 0), (PANEL_PX - 1, PANEL_PX - 1), FRAME_BGR, 1)  # white maps end somewhere
    header = np.full((32, PANEL_PX, 3), 255, np.uint8)
    cv2.putText(header, title, (8, 23), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([header, panel])


def _legend(classes: np.ndarray, occupied_ids: tuple[int, ...], height: int) -> np.ndarray:
    legend = np.full((height, LEGEND_PX, 3), 255, np.uint8)
    counts = np.bincount(classes.ravel(), minlength=len(SemanticClass))
    y = 56
    for cls in SemanticClass:
        r, g, b = DISPLAY_COLOURS_RGB[cls]
        cv2.rectangle(legend, (10, y - 14), (30, y + 4), (b, g, r), -1)
        cv2.rectangle(legend, (10, y - 14), (30, y + 4), (0, 0, 0), 1)
        mark = " *" if int(cls) in occupied_ids else ""
        text = f"{cls.label}{mark}  {100 * counts[cls] / classes.size:.1f}%"
        cv2.putText(legend, text, (38, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        y += 28
    cv2.putText(legend, "* occupied", (10, y + 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return legend


def map_preview(
    snapshot: np.ndarray, classes: np.ndarray, occupied: np.ndarray, occupied_ids: tuple[int, ...], title: str
) -> np.ndarray:
    """Snapshot, semantic raster with a legend, and occupancy grid side by side (BGR)."""
    fraction = float(occupied.mean())
    panels = [
        _panel(snapshot, f"{title}: snapshot"),
        _panel(class_colour_image(classes), "semantic classes"),
        _panel(np.where(occupied, 0, 255).astype(np.uint8), f"occupancy {100 * fraction:.1f}% (black)"),
    ]
    gap = np.full((panels[0].shape[0], GAP_PX * 4, 3), 255, np.uint8)
    legend = _legend(classes, occupied_ids, panels[0].shape[0])
    return np.hstack([panels[0], gap, panels[1], legend, panels[2]])


HATCH_PX = 6
"""Spacing of the diagonal hatching over occupied cells in the card's episode drawings."""


def draw_episode(episode: EpisodeRecord, classes: np.ndarray | None = None, size_px: int = 500) -> np.ndarray:
    """One episode drawn as :func:`draw_episodes` draws a map's."""
    return draw_episodes([episode], classes, size_px)


PATH_BGR = ((200, 90, 20), (150, 40, 150), (20, 140, 200))
"""A map's paths in turn: blue, purple, orange (starts green, goals red)."""


def draw_episodes(
    episodes: list[EpisodeRecord], classes: np.ndarray | None = None, size_px: int = 500
) -> np.ndarray:
    """Episodes of one map on it: each A* path, its start (green) and goal (red), and a scale bar. With the
    map's class raster (``classify/<id>.png``), each class in the previews' display colours and the occupied
    cells hatched over them, so that a park that is free and a meadow that is not look different; without
    it, the occupancy in grey."""
    grid = episodes[0].map.occupied
    scale = size_px / max(grid.shape)
    if classes is None:
        image = cv2.cvtColor(np.where(grid, 40, 245).astype(np.uint8), cv2.COLOR_GRAY2BGR)
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    else:
        size = (round(grid.shape[1] * scale), round(grid.shape[0] * scale))
        image = cv2.resize(class_colour_image(classes), size, interpolation=cv2.INTER_NEAREST)
        occupied = cv2.resize(grid.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool)
        rows, cols = np.indices(occupied.shape)
        hatch = occupied & ((rows + cols) % HATCH_PX < 2)
        image[hatch] = (30, 30, 30)
    for i, episode in enumerate(episodes):
        points = np.round((episode.path[:, ::-1] + 0.5) * scale).astype(np.int32)
        cv2.polylines(image, [points.reshape(-1, 1, 2)], False, PATH_BGR[i % len(PATH_BGR)], 2, cv2.LINE_AA)
    for episode in episodes:
        for (r, c), colour in ((episode.start, (40, 170, 40)), (episode.goal, (40, 40, 220))):
            centre = (round((c + 0.5) * scale), round((r + 0.5) * scale))
            cv2.circle(image, centre, max(3, size_px // 70), colour, -1, cv2.LINE_AA)
    scale_bar(image, scale / episodes[0].map.resolution_m)
    return image


def scale_bar(image: np.ndarray, px_per_m: float) -> None:
    """A bar of a round length (about a fifth of the width) with its length, bottom left, in place."""
    target = image.shape[1] / 5 / px_per_m
    metres = max(m for m in (1, 2, 5, 10, 20, 25, 50, 100, 200, 250, 500, 1000) if m <= max(target, 1))
    length = round(metres * px_per_m)
    x, y = 10, image.shape[0] - 12
    cv2.rectangle(image, (x - 4, y - 22), (x + length + 4, y + 6), (255, 255, 255), -1)
    cv2.rectangle(image, (x, y - 2), (x + length, y + 2), (0, 0, 0), -1)
    cv2.putText(image, f"{metres} m", (x, y - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)


def write_map_preview(ctx: StageContext, item: str) -> Path:
    """Draw and write ``previews/<item>.png`` from the fetch, classify and occupancy outputs; a map id
    that is not among them is refused with the ids there are."""
    known = sorted(p.stem for p in ctx.stage_dir(OccupancyStage.name).glob("*.png"))
    if item not in known:
        shown = ", ".join(known[:6]) + (f", … ({len(known)} in all)" if len(known) > 6 else "")
        there = f"the maps with an occupancy grid are {shown}" if known else "no map has a grid yet"
        raise StageError(f"{ctx.recipe.name}: no map {item!r}; {there}")
    image = map_preview(
        read_png(ctx.stage_dir(FetchStage.name) / f"{item}.png", colour=True),
        read_png(ctx.stage_dir(ClassifyStage.name) / f"{item}.png", colour=False),
        read_occupancy(ctx.stage_dir(OccupancyStage.name) / f"{item}.png"),
        ctx.recipe.occupancy.occupied_ids(),
        f"{ctx.recipe.name} {item}",
    )
    return write_png(ctx.stage_dir(PreviewsStage.name) / f"{item}.png", image)


def sampled(item: str, fraction: float) -> bool:
    """Whether ``item`` is in the ``fraction`` of items drawn: a hash of its id, so the choice is the same
    on every run and does not move when other items come or go."""
    return int.from_bytes(hashlib.sha256(item.encode()).digest()[:8], "big") < fraction * 2**64


class PreviewsStage(Stage):
    """One picture per map."""

    name = "previews"
    upstream = (OccupancyStage.name,)

    def settings(self, recipe: Recipe) -> dict[str, Any]:
        return dataclasses.asdict(recipe.previews)

    def items(self, ctx: StageContext) -> dict[str, Any]:
        maps = sorted(ctx.upstream_done[OccupancyStage.name])
        return dict.fromkeys(m for m in maps if sampled(m, ctx.recipe.previews.fraction))

    def run_item(self, ctx: StageContext, env: Any, item: str, payload: Any) -> list[Path]:
        return [write_map_preview(ctx, item)]
