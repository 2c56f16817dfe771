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
HATCH_BGR = (30, 30, 30)
"""The hatching's dark grey: no class's display colour."""
START_BGR = (40, 170, 40)
"""A start's dot: green."""
GOAL_BGR = (40, 40, 220)
"""A goal's dot: red."""
PATH_BGR = ((200, 90, 20), (150, 40, 150), (20, 140, 200))
"""A map's paths in turn: blue, purple, orange."""
GREY_OCCUPIED, GREY_FREE = 40, 245
"""The occupancy's greys in a drawing without the class raster."""


def draw_episode(episode: EpisodeRecord, classes: np.ndarray | None = None, size_px: int = 500) -> np.ndarray:
    """One episode drawn as :func:`draw_episodes` draws a map's."""
    return draw_episodes([episode], classes, size_px)


def drawn_classes(classes: np.ndarray, size_px: int) -> np.ndarray:
    """The class raster as :func:`draw_episodes` paints it, nearest neighbour to ``size_px`` on its longer
    side: the classes a drawing shows, for its legend (a class of a few cells may fall between samples)."""
    scale = size_px / max(classes.shape)
    size = (round(classes.shape[1] * scale), round(classes.shape[0] * scale))
    return cv2.resize(classes, size, interpolation=cv2.INTER_NEAREST)


def hatch(image: np.ndarray, occupied: np.ndarray) -> None:
    """Diagonal dark lines over ``occupied`` pixels, in place: the classes stay readable between them."""
    rows, cols = np.indices(occupied.shape)
    image[occupied & ((rows + cols) % HATCH_PX < 2)] = HATCH_BGR


def marker_radius(size_px: int) -> int:
    """A start's or goal's dot radius on a drawing ``size_px`` wide."""
    return max(3, size_px // 70)


def draw_episodes(
    episodes: list[EpisodeRecord], classes: np.ndarray | None = None, size_px: int = 500
) -> np.ndarray:
    """Episodes of one map on it: each A* path, its start (green) and goal (red), and a scale bar in a
    corner none of them is drawn in. With the map's class raster (``classify/<id>.png``), each class in the
    previews' display colours and the occupied cells hatched over them, so that a park that is free and a
    meadow that is not look different; without it, the occupancy in grey."""
    grid = episodes[0].map.occupied
    scale = size_px / max(grid.shape)
    if classes is None:
        grey = np.where(grid, GREY_OCCUPIED, GREY_FREE).astype(np.uint8)
        image = cv2.resize(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), None, fx=scale, fy=scale,
                           interpolation=cv2.INTER_AREA)  # fmt: skip
    else:
        image = class_colour_image(drawn_classes(classes, size_px))
        size = image.shape[1::-1]
        hatch(image, cv2.resize(grid.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool))
    marks = np.zeros(image.shape[:2], np.uint8)  # what the scale bar must not cover: 1 path, 2 a dot
    for i, episode in enumerate(episodes):
        points = np.round((episode.path[:, ::-1] + 0.5) * scale).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(image, [points], False, PATH_BGR[i % len(PATH_BGR)], 2, cv2.LINE_AA)
        cv2.polylines(marks, [points], False, 1, 4)
    radius = marker_radius(size_px)
    for episode in episodes:
        for (r, c), colour in ((episode.start, START_BGR), (episode.goal, GOAL_BGR)):
            centre = (round((c + 0.5) * scale), round((r + 0.5) * scale))
            cv2.circle(image, centre, radius, colour, -1, cv2.LINE_AA)
            cv2.circle(marks, centre, radius + 2, 2, -1)
    scale_bar(image, scale / episodes[0].map.resolution_m, marks)
    return image


def scale_bar(image: np.ndarray, px_per_m: float, marks: np.ndarray | None = None) -> None:
    """A bar of a round length (about a fifth of the width) with its length on a white box, in place: in
    the first of the bottom-left, bottom-right, top-left and top-right corners and the middles of the bottom
    and top edges that covers the least of ``marks`` (nonzero where something is drawn, 2 a start's or
    goal's dot, which outweighs any path), so that it hides nothing where some place is free."""
    target = image.shape[1] / 5 / px_per_m
    metres = max(m for m in (1, 2, 5, 10, 20, 25, 50, 100, 200, 250, 500, 1000) if m <= max(target, 1))
    length = round(metres * px_per_m)
    height, width = image.shape[:2]
    box_w, box_h = length + 8, 28
    left, right, middle, bottom, top = 6, width - 6 - box_w, (width - box_w) // 2, height - 6 - box_h, 6
    places = [(left, bottom), (right, bottom), (left, top), (right, top), (middle, bottom), (middle, top)]
    weight = np.zeros((height, width), np.int64) if marks is None else np.where(marks >= 2, marks.size, marks)

    def covered(place: tuple[int, int]) -> int:
        x, y = place
        return int(weight[max(y, 0) : y + box_h + 1, max(x, 0) : x + box_w + 1].sum())

    x, y = min(places, key=covered)  # the first of equals
    cv2.rectangle(image, (x, y), (x + box_w, y + box_h), (255, 255, 255), -1)
    cv2.rectangle(image, (x + 4, y + 20), (x + 4 + length, y + 24), (0, 0, 0), -1)
    cv2.putText(image, f"{metres} m", (x + 4, y + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)  # fmt: skip


LEGEND_ROW_PX = 24


def episode_legend(
    class_ids: list[int], occupied_ids: tuple[int, ...], grey: bool = False
) -> tuple[np.ndarray, list[str]]:
    """The key to :func:`draw_episodes`' drawings (BGR) and its entries in words (its alt text): a swatch
    per class in ``class_ids`` as the drawings paint it (occupied ones hatched), the occupancy's greys where
    a drawing had no class raster (``grey``), then the start's and goal's dots and a path."""
    swatches: list[tuple[str, tuple[int, ...], bool]] = []
    for cls in (SemanticClass(i) for i in sorted(set(class_ids))):
        occupied = int(cls) in occupied_ids
        swatches.append(
            (
                cls.label + (" (occupied, hatched)" if occupied else ""),
                DISPLAY_COLOURS_RGB[cls][::-1],
                occupied,
            )
        )
    if grey:
        swatches += [
            ("occupied (no class raster)", (GREY_OCCUPIED,) * 3, False),
            ("free", (GREY_FREE,) * 3, False),
        ]
    marks = [("start", START_BGR), ("goal", GOAL_BGR), ("A* path", PATH_BGR[0])]
    labels = [label for label, *_ in swatches] + [label for label, _ in marks]
    font = cv2.FONT_HERSHEY_SIMPLEX
    text_px = max(cv2.getTextSize(label, font, 0.45, 1)[0][0] for label in labels)
    legend = np.full((len(labels) * LEGEND_ROW_PX + 8, 52 + text_px, 3), 255, np.uint8)
    tops = [4 + i * LEGEND_ROW_PX for i in range(len(labels))]
    for top, (_, colour, occupied) in zip(tops, swatches, strict=False):
        swatch = legend[top + 3 : top + 21, 10:34]
        swatch[:] = colour
        if occupied:
            hatch(swatch, np.ones(swatch.shape[:2], bool))
        cv2.rectangle(legend, (9, top + 2), (34, top + 21), (0, 0, 0), 1)
    for top, (label, colour) in zip(tops[len(swatches) :], marks, strict=True):
        if label == "A* path":
            cv2.line(legend, (10, top + 12), (34, top + 12), colour, 2, cv2.LINE_AA)
        else:
            cv2.circle(legend, (22, top + 12), 7, colour, -1, cv2.LINE_AA)
    for top, label in zip(tops, labels, strict=True):
        cv2.putText(legend, label, (42, top + 17), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return legend, labels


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
