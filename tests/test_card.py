"""The dataset card and the drawings of episodes on their maps (the card's and the browser's), on the small
real Kluuvi dataset: the caption says what the drawings show and a legend names their colours, the region is
printed to about a tenth of a metre, the histograms count in whole numbers, and the scale bar hides no start,
goal or path."""

from __future__ import annotations

import dataclasses
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.frozen.dataset import Dataset, EpisodeRecord
from pipeline.jobs.stage import StageContext
from pipeline.recipe import load_recipe
from pipeline.recipe.region import RegionTable
from pipeline.semantics.palette import SemanticClass
from pipeline.stages.card import histogram, write_card
from pipeline.stages.previews import (
    DISPLAY_COLOURS_RGB,
    GOAL_BGR,
    START_BGR,
    draw_episodes,
    marker_radius,
)

SIZE_PX = 360
"""The browser's drawings."""


def city_dir(dataset: Dataset) -> Path:
    return dataset.shard_dirs[0].parent


def classes_of(dataset: Dataset, episode: EpisodeRecord) -> np.ndarray:
    raster = city_dir(dataset) / "classify" / f"{episode.map.map_id.rsplit('/', 1)[-1]}.png"
    return cv2.imread(str(raster), cv2.IMREAD_UNCHANGED)


def test_the_cards_caption_says_what_its_episodes_are_drawn_on_and_its_legend_names_their_colours(
    kluuvi_dataset: Dataset,
) -> None:
    """The drawings show the classes in the previews' colours with obstacles hatched, not the occupancy
    grid: the caption says so, and the legend has a swatch of every class that covers 0.1 % of a drawing,
    none of a class no drawing shows, and the start's and goal's dots."""
    shards = city_dir(kluuvi_dataset) / "shards"
    episodes = (shards / "README.md").read_text().split("## Episodes")[1].split("## Files")[0]
    assert "occupancy grid" not in episodes and "dark = occupied" not in episodes
    assert "semantic classes" in episodes and "hatched" in episodes and "legend" in episodes
    shown = re.findall(r"^- `([^`]+)`", episodes, re.MULTILINE)
    seen: set[SemanticClass] = set()  # in at least 0.1 % of a drawing
    for episode_id in shown:
        drawn = cv2.imread(str(shards / "card" / f"{episode_id.replace('/', '_')}.png"))
        classes = classes_of(kluuvi_dataset, kluuvi_dataset.episode(episode_id))
        small = cv2.resize(classes, drawn.shape[1::-1], interpolation=cv2.INTER_NEAREST)
        counts = np.bincount(small.ravel(), minlength=len(SemanticClass))
        seen |= {cls for cls in SemanticClass if counts[cls] >= 0.001 * small.size}
    assert shown and {SemanticClass.BUILDING, SemanticClass.ROAD} <= seen
    alt = re.search(r"!\[legend: ([^\]]+)\]\(card/legend\.png\)", episodes)
    assert alt is not None
    named = alt.group(1).replace(" (occupied, hatched)", "").split(", ")
    assert named == [c.label for c in sorted(seen)] + ["start", "goal", "A* path"]
    assert "building (occupied, hatched)" in alt.group(1) and "road (occupied" not in alt.group(1)
    legend = cv2.imread(str(shards / "card" / "legend.png"))
    for cls in set(SemanticClass) - {SemanticClass.ROAD}:  # road is white, as the legend's paper
        painted = (legend == DISPLAY_COLOURS_RGB[cls][::-1]).all(axis=-1).sum()
        assert (painted >= 150) if cls in seen else (painted == 0), cls.label  # a swatch is 24 x 18 px
    for dot in (START_BGR, GOAL_BGR):
        assert (legend == dot).all(axis=-1).sum() > 50


def test_the_card_prints_the_region_to_a_tenth_of_a_metre(kluuvi_dataset: Dataset, tmp_path: Path) -> None:
    """A region given by its centre and size has corners of 15 decimals; the card prints 6 (0.1 m)."""
    source = city_dir(kluuvi_dataset)
    copy = tmp_path / "kluuvi"
    shutil.copytree(source, copy, ignore=shutil.ignore_patterns("cache", "ledger.sqlite", "browser"))
    recipe = load_recipe(source.parent.parent / "kluuvi.toml")
    region = RegionTable(center_lat=60.16954, center_lon=24.9451, width_km=0.12, height_km=0.12).region()
    assert len(repr(region.west).split(".")[1]) > 6  # what was printed as it is
    write_card(StageContext(dataclasses.replace(recipe, region=region), copy), browser=False)
    line = next(
        s for s in (copy / "shards" / "README.md").read_text().splitlines() if s.startswith("Region ")
    )
    numbers = re.match(r"Region (\S+), (\S+) - (\S+), (\S+) \(WGS84\)", line)
    assert numbers is not None, line
    corners = (region.west, region.south, region.east, region.north)
    for printed, corner in zip(numbers.groups(), corners, strict=True):
        assert len(printed.split(".")[1]) <= 6 and abs(float(printed) - corner) <= 5e-7, line


def test_the_histograms_count_in_whole_numbers(kluuvi_dataset: Dataset) -> None:
    """Four maps make counts of 0-2 per bin, which matplotlib would tick at 0.25."""
    lengths = kluuvi_dataset.episode_table(["path_length_m"])["path_length_m"].to_pylist()
    ax = histogram(lengths, "A* path length per episode", "metres").axes[0]
    low, high = ax.get_ylim()
    ticks = [t for t in ax.get_yticks() if low <= t <= high]
    assert high < 5 and len(ticks) >= 2 and all(float(t).is_integer() for t in ticks), ticks


def bar_box(image: np.ndarray) -> tuple[int, int, int, int]:
    """The white box round the drawing's scale bar (left, top, right, bottom), found from the bar: the
    widest run of pure black, which no class colour, hatching or path has."""
    black = (image == 0).all(axis=-1).astype(np.uint8)
    _, _, stats, _ = cv2.connectedComponentsWithStats(black, connectivity=4)
    x, y, w, h = stats[1 + int(np.argmax(stats[1:, cv2.CC_STAT_WIDTH])), :4]
    assert h == 5 and w > 20, (w, h)
    return x - 4, y - 20, x + w + 4, y + h + 4


def dot_boxes(episodes: list[EpisodeRecord], size_px: int) -> list[tuple[int, int, int, int]]:
    """Each start's and goal's dot as drawn: its box."""
    scale, radius = size_px / max(episodes[0].map.occupied.shape), marker_radius(size_px)
    boxes = []
    for e in episodes:
        for r, c in (e.start, e.goal):
            x, y = round((c + 0.5) * scale), round((r + 0.5) * scale)
            boxes.append((x - radius, y - radius, x + radius, y + radius))
    return boxes


def overlaps(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]


def assert_bar_hides_nothing(image: np.ndarray, episodes: list[EpisodeRecord], size_px: int) -> None:
    box = bar_box(image)
    for dot in dot_boxes(episodes, size_px):
        assert not overlaps(box, dot), (box, dot)
        centre = image[(dot[1] + dot[3]) // 2, (dot[0] + dot[2]) // 2].astype(int)
        # a dot's colour, not the bar's white; one map's episodes may share a cell (or nearly: a later
        # dot's antialiased edge on an earlier one)
        assert min(np.abs(centre - colour).max() for colour in (START_BGR, GOAL_BGR)) < 40, (dot, centre)
    scale = size_px / max(episodes[0].map.occupied.shape)
    for e in episodes:
        points = np.round((e.path[:, ::-1] + 0.5) * scale)
        inside = (points[:, 0] >= box[0] - 1) & (points[:, 0] <= box[2] + 1)
        inside &= (points[:, 1] >= box[1] - 1) & (points[:, 1] <= box[3] + 1)
        assert not inside.any(), (e.episode_id, box)


def straight(episode: EpisodeRecord, start: tuple[int, int], goal: tuple[int, int]) -> EpisodeRecord:
    """``episode`` moved to run straight from ``start`` to ``goal`` on its map."""
    n = max(abs(goal[0] - start[0]), abs(goal[1] - start[1])) + 1
    path = np.round(np.linspace(start, goal, n)).astype(np.int32)
    return dataclasses.replace(episode, start=start, goal=goal, path=path)


def test_the_scale_bar_hides_no_start_goal_or_path_of_the_real_maps(kluuvi_dataset: Dataset) -> None:
    for episodes in kluuvi_dataset.episodes_by_map():
        image = draw_episodes(episodes, classes_of(kluuvi_dataset, episodes[0]), SIZE_PX)
        assert_bar_hides_nothing(image, episodes, SIZE_PX)


@pytest.mark.parametrize(
    "corners",
    [
        ("bottom-left",),  # helsinki/r0004c0001/0: its goal under the bar's box
        ("bottom-left", "bottom-right"),
        ("bottom-left", "bottom-right", "top-left"),
        ("bottom-left", "bottom-right", "top-left", "top-right"),
    ],
)
def test_the_scale_bar_moves_to_a_corner_without_a_goal(
    kluuvi_dataset: Dataset, corners: tuple[str, ...]
) -> None:
    """Goals in the corners the bar would take: it takes the next free place, and every dot stays seen."""
    episode = next(iter(kluuvi_dataset.episodes()))
    side = episode.map.occupied.shape[0]
    at = {"bottom-left": (side - 8, 8), "bottom-right": (side - 8, side - 8), "top-left": (8, 8),
          "top-right": (8, side - 8)}  # fmt: skip
    centre = (side // 2, side // 2)
    episodes = [straight(episode, centre, at[corner]) for corner in corners]
    image = draw_episodes(episodes, classes_of(kluuvi_dataset, episode), SIZE_PX)
    assert_bar_hides_nothing(image, episodes, SIZE_PX)
