"""The classify, occupancy, filter and previews stages on a small real Helsinki region."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.base.images import read_json, read_occupancy
from pipeline.frozen.dataset import CLASS_SHARES, Dataset
from pipeline.jobs.runner import Pipeline
from pipeline.jobs.stage import StageContext
from pipeline.recipe import load_recipe
from pipeline.recipe.settings import PreviewSettings
from pipeline.semantics.palette import SemanticClass
from pipeline.stages import all_stages
from pipeline.stages.previews import (
    DISPLAY_COLOURS_RGB,
    FRAME_BGR,
    PANEL_PX,
    PreviewsStage,
    draw_episode,
    map_preview,
    sampled,
    snapshot_mosaic,
)
from tests.conftest import kluuvi_recipe

REPO = Path(__file__).resolve().parent.parent


def recipe_file(tmp_path: Path, occupancy: str = "") -> Path:
    return kluuvi_recipe(tmp_path, occupancy)


def cli(tmp: Path, command: str, *rest: str) -> list[str]:
    """``python -m pipeline --data-dir TMP/data COMMAND <the Kluuvi recipe> REST...``."""
    return [
        sys.executable,
        "-m",
        "pipeline",
        "--data-dir",
        str(tmp / "data"),
        command,
        str(recipe_file(tmp)),
        *rest,
    ]


def completed(reports) -> dict[str, int]:
    return {r.stage: r.completed for r in reports}


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> tuple[Path, Pipeline]:
    tmp = tmp_path_factory.mktemp("kluuvi")
    pipeline = Pipeline(load_recipe(recipe_file(tmp)), all_stages(), tmp / "data")
    assert all(not r.failed for r in pipeline.run(jobs=2, progress=False))
    return tmp, pipeline


def test_classify_writes_the_metric_grid_with_shares(built: tuple[Path, Pipeline]) -> None:
    _, pipeline = built
    raster = cv2.imread(str(pipeline.city_dir / "classify" / "r0000c0000.png"), cv2.IMREAD_UNCHANGED)
    assert raster.shape == (600, 600) and raster.dtype == np.uint8  # 60 m at 0.1 m
    assert raster.max() < len(SemanticClass)
    meta = read_json(pipeline.city_dir / "classify" / "r0000c0000.json")
    assert meta["grid_size_px"] == [600, 600] and abs(meta["resolution_m"] - 0.1) < 1e-3
    assert abs(sum(meta["class_shares"].values()) - 1) < 1e-9
    assert 0 <= meta["unclaimed_share"] < 0.05 and meta["resolved_share"] >= meta["unclaimed_share"]
    assert meta["class_shares"]["building"] > 0.1  # a city block


def test_occupancy_is_a_1bit_grid_of_the_occupied_classes(built: tuple[Path, Pipeline]) -> None:
    _, pipeline = built
    png = pipeline.city_dir / "occupancy" / "r0000c0000.png"
    assert png.read_bytes()[24] == 1  # IHDR bit depth
    occupied = read_occupancy(png)
    classes = cv2.imread(str(pipeline.city_dir / "classify" / "r0000c0000.png"), cv2.IMREAD_UNCHANGED)
    expected = np.isin(
        classes,
        [SemanticClass.BUILDING, SemanticClass.WATER, SemanticClass.SPORTS_PITCH, SemanticClass.GRASS_MEADOW],
    )
    assert (occupied == expected).all()
    meta = read_json(pipeline.city_dir / "occupancy" / "r0000c0000.json")
    assert meta["occupancy_fraction"] == pytest.approx(expected.mean())


def test_filter_lists_kept_and_rejected_maps(built: tuple[Path, Pipeline]) -> None:
    _, pipeline = built
    summary = read_json(pipeline.city_dir / "filter" / "summary.json")
    assert sorted(summary["kept"] + list(summary["rejected"])) == sorted(summary["occupancy_fractions"])
    assert len(summary["occupancy_fractions"]) == 4
    for name, fraction in summary["occupancy_fractions"].items():
        assert (name in summary["kept"]) == (fraction >= 0.05)
    assert (pipeline.city_dir / "previews" / "r0001c0001.png").exists()


def test_changing_the_occupied_classes_reruns_only_occupancy_and_after(built: tuple[Path, Pipeline]) -> None:
    tmp, _ = built
    changed = Pipeline(
        load_recipe(recipe_file(tmp, 'occupied = ["building"]\nmin_fraction = 0.9')),
        all_stages(),
        tmp / "data",
    )
    reports = completed(changed.run(jobs=1, progress=False))
    assert {
        k: reports[k] for k in ("viewpoints", "fetch", "classify", "occupancy", "filter", "previews")
    } == {"viewpoints": 0, "fetch": 0, "classify": 0, "occupancy": 4, "filter": 4, "previews": 4}
    summary = read_json(changed.city_dir / "filter" / "summary.json")
    assert summary["kept"] == [] and len(summary["rejected"]) == 4  # no 60 m map is 90 % buildings
    # Back to the paper's settings: only the stages after classify rerun again.
    again = completed(Pipeline(load_recipe(recipe_file(tmp)), all_stages(), tmp / "data").run(progress=False))
    assert again["classify"] == 0 and again["occupancy"] == 4


def test_previews_draw_a_stable_sample_of_maps(built: tuple[Path, Pipeline]) -> None:
    ids = [f"r{r:04d}c{c:04d}" for r in range(100) for c in range(100)]
    chosen = [m for m in ids if sampled(m, 0.05)]
    assert 400 < len(chosen) < 600  # 5 % of 10 000, by a hash
    assert chosen == [m for m in ids[:5000] if sampled(m, 0.05)] + [m for m in ids[5000:] if sampled(m, 0.05)]
    assert all(sampled(m, 1.0) for m in ids) and not any(sampled(m, 0.0) for m in ids)
    tmp, _ = built
    recipe = load_recipe(recipe_file(tmp))
    upstream = {"occupancy": {m: [] for m in ids[:200]}}
    for fraction, drawn in ((0.0, []), (0.05, [m for m in ids[:200] if sampled(m, 0.05)]), (1.0, ids[:200])):
        ctx = StageContext(dataclasses.replace(recipe, previews=PreviewSettings(fraction)), tmp, upstream)
        assert list(PreviewsStage().items(ctx)) == drawn


def test_cli_classify_classes_and_preview(built: tuple[Path, Pipeline], tmp_path: Path) -> None:
    tmp, pipeline = built
    out = tmp_path / "classes.png"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline",
            "classify",
            str(pipeline.city_dir / "fetch" / "r0000c0000.png"),
            str(out),
        ],
        capture_output=True,
        text=True,
        check=True,
        cwd=REPO,
    )
    report = json.loads(run.stdout)
    # One spelling in data (the shards' struct fields), one for people; `classes` gives both.
    assert list(report["class_shares"]) == [f.name for f in CLASS_SHARES]
    ids = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    snapshot = cv2.imread(str(pipeline.city_dir / "fetch" / "r0000c0000.png"))
    assert ids.ndim == 2 and ids.shape == snapshot.shape[:2] and ids.max() <= 14
    # Beside the ids (which look black), the same classes in display colours, one colour per class.
    assert report["colour"] == str(tmp_path / "classes-colour.png")
    coloured = cv2.imread(report["colour"], cv2.IMREAD_COLOR)
    assert coloured.shape == (*ids.shape, 3)
    for class_id in np.unique(ids)[:4]:
        painted = np.unique(coloured[ids == class_id].reshape(-1, 3), axis=0)
        assert len(painted) == 1 and painted[0].max() > 60

    classes = json.loads(
        subprocess.run(
            [sys.executable, "-m", "pipeline", "classes"],
            capture_output=True,
            text=True,
            check=True,
            cwd=REPO,
        ).stdout
    )
    by_name = {c["name"]: c for c in classes}
    assert (
        len(classes) == 15 and by_name["building"]["id"] == 14 and by_name["building"]["occupied_by_default"]
    )
    assert "#d9d0c9" in by_name["building"]["colours"] and "#aae0cb" in by_name["sports pitch"]["colours"]
    assert [c["key"] for c in classes] == [f.name for f in CLASS_SHARES]
    assert (by_name["grass/meadow"]["key"], by_name["school/university/hospital"]["key"]) == (
        "grass_meadow",
        "school_university_hospital",
    )
    assert "#ffffff" in by_name["road"]["colours"] and "#fcd6a4" in by_name["road"]["colours"]

    preview = subprocess.run(
        cli(tmp, "preview", "r0000c0001"),
        capture_output=True,
        text=True,
        check=True,
        cwd=REPO,
    )
    path = Path(preview.stdout.strip())
    assert path == pipeline.city_dir / "previews" / "r0000c0001.png"
    assert cv2.imread(str(path)).shape[1] > 3 * 600


def test_the_contact_sheet_names_each_map_and_the_preview_panels_are_framed(
    built: tuple[Path, Pipeline],
) -> None:
    _, pipeline = built
    fetch = pipeline.city_dir / "fetch"
    mosaic = snapshot_mosaic(fetch, cell_px=256)
    n_rows = 1 + max(int(p.stem[1:5]) for p in fetch.glob("*.png"))
    top = (n_rows - 1) * (256 + 2)  # row 0, the southernmost, is the bottom row of cells
    raw = cv2.resize(cv2.imread(str(fetch / "r0000c0000.png")), (256, 256), interpolation=cv2.INTER_AREA)
    (width, height), base = cv2.getTextSize("r0000c0000", cv2.FONT_HERSHEY_SIMPLEX, 256 / 640, 1)
    box = mosaic[top + 3 : top + 7 + height + base, 3 : 7 + width]  # the label's white box
    assert not np.array_equal(box, raw[: box.shape[0], 3 : 7 + width])
    assert (box == 255).all(axis=-1).mean() > 0.4 and (box < 60).all(axis=-1).mean() > 0.05  # text on white
    free = np.zeros((50, 50), bool)
    preview = map_preview(np.full((50, 50, 3), 200, np.uint8), np.zeros((50, 50), np.uint8), free, (14,), "m")
    occupancy = preview[32:, -PANEL_PX:]  # below the header; all white inside
    assert (occupancy[0] == FRAME_BGR).all() and (occupancy[:, -1] == FRAME_BGR).all()
    assert (occupancy[1:-1, 1:-1] == 255).all()


def test_the_cards_episodes_show_the_classes_with_obstacles_hatched_and_a_scale_bar(
    built: tuple[Path, Pipeline],
) -> None:
    _, pipeline = built
    dataset = Dataset([pipeline.city_dir / "shards"])
    episode = dataset.episode(dataset.episode_ids()[0])
    raster = pipeline.city_dir / "classify" / f"{episode.map.map_id.rsplit('/', 1)[-1]}.png"
    classes = cv2.imread(str(raster), cv2.IMREAD_UNCHANGED)
    image = draw_episode(episode, classes, size_px=400)
    small = cv2.resize(classes, image.shape[1::-1], interpolation=cv2.INTER_NEAREST)
    occupied = cv2.resize(episode.map.occupied.astype(np.uint8), image.shape[1::-1], cv2.INTER_NEAREST) > 0
    for cls in (SemanticClass.BUILDING, SemanticClass.ROAD):
        r, g, b = DISPLAY_COLOURS_RGB[cls]
        painted = (image == (b, g, r)).all(axis=-1)
        assert painted[small == cls].mean() > 0.5, cls.label  # drawn in its own colour, not black
    hatched = (image == (30, 30, 30)).all(axis=-1)
    assert 0.1 < hatched[occupied].mean() < 0.5 and hatched[~occupied].mean() < 0.05
    bar = image[-20:-8, 10:60]
    assert (bar == 0).all(axis=-1).mean() > 0.2  # the bar, bottom left, labelled above it
    plain = draw_episode(episode, size_px=400)  # without the classes: the occupancy in grey
    assert plain.shape == image.shape and (plain[occupied] == 40).all(axis=-1).mean() > 0.5
    # The card stage draws them so (its pictures are the episodes it shows).
    drawn = sorted((pipeline.city_dir / "shards" / "card").glob("kluuvi_*.png"))
    assert drawn and any((cv2.imread(str(p)) == (30, 30, 30)).all(axis=-1).any() for p in drawn)


def test_a_raster_of_water_is_occupied_under_the_default_recipe_end_to_end() -> None:
    """The paper's occupied classes include water: its carto fill, classified with the embedded recipe's
    palette and threshold and collapsed with its occupied classes, is an obstacle in every cell; a
    residential fill beside it is free."""
    from pipeline.semantics.colour_table import palette_lut
    from pipeline.semantics.palette import CARTO_AREAS, get_palette, hex_to_rgb
    from pipeline.stages.classify import classify_image
    from pipeline.stages.occupancy import occupancy_grid

    recipe = load_recipe("helsinki")
    lut = palette_lut(get_palette(recipe.tiles.palette), recipe.classify.max_colour_distance)
    raster = np.zeros((64, 64, 3), np.uint8)
    for rows, cls in ((slice(0, 32), SemanticClass.WATER), (slice(32, 64), SemanticClass.RESIDENTIAL)):
        raster[rows] = hex_to_rgb(CARTO_AREAS[cls].fill)[::-1]  # OpenCV's BGR
    grid = occupancy_grid(classify_image(raster, lut).classes, recipe.occupancy.occupied_ids())
    assert grid[:32].all() and not grid[32:].any()


@pytest.mark.parametrize(("occupied", "kept"), [(200_000, True), (199_999, False), (200_001, True)])
def test_a_map_exactly_at_the_minimum_occupied_share_is_kept(occupied: int, kept: bool) -> None:
    """The filter keeps maps with an occupied share of at least 5 % (the paper's): 200 000 of 2000 × 2000
    cells is exactly 0.05 and is kept."""
    from pipeline.recipe.settings import OccupancySettings
    from pipeline.stages.filter import is_kept

    grid = np.zeros(2000 * 2000, bool)
    grid[:occupied] = True
    assert is_kept(float(grid.mean()), OccupancySettings().min_fraction) is kept


def test_a_map_id_that_is_not_there_is_refused_naming_those_that_are(built: tuple[Path, Pipeline]) -> None:
    """One line of ours, with ids to choose from, and no OpenCV warning before it."""
    tmp, _ = built
    wrong = subprocess.run(cli(tmp, "preview", "r0099c0001"), capture_output=True, text=True, cwd=REPO)
    lines = wrong.stderr.strip().splitlines()
    assert wrong.returncode != 0 and len(lines) == 1, wrong.stderr
    assert "no map 'r0099c0001'" in lines[0] and "r0000c0001" in lines[0] and "WARN" not in wrong.stderr


def test_the_end_of_a_run_says_what_the_dataset_holds_and_where(built: tuple[Path, Pipeline]) -> None:
    """A resumed run (every item done) ends with the maps and episodes the shards hold, what was dropped
    and why (as the filter and pairs stages recorded it), and the paths of the shards, card, splits and
    browser, each of which exists."""
    tmp, pipeline = built
    run = subprocess.run(
        cli(tmp, "run", "--no-progress"), capture_output=True, text=True, check=True, cwd=REPO
    )
    counts = json.loads((pipeline.city_dir / "shards" / "manifest.json").read_text())["counts"]
    lines = run.stdout.strip().splitlines()
    shards = pipeline.city_dir / "shards"
    head = f"kluuvi: {counts['maps']} maps, {counts['episodes']} episodes in {shards}"
    named = {line.split(": ")[0].strip(): line.split(": ", 1)[1] for line in lines[lines.index(head) + 1 :]}
    under = len(json.loads((pipeline.city_dir / "filter" / "summary.json").read_text())["rejected"])
    pairs = [json.loads(f.read_text()) for f in (pipeline.city_dir / "pairs").glob("*.json")]
    unpaired = sum(1 for record in pairs if record["dropped_reason"])
    if under or unpaired:
        assert named.pop("dropped").startswith(
            f"{under} viewpoint(s) under the occupancy minimum, {unpaired} "
        )
    assert set(named) == {"card", "splits", "browser"} and all(Path(p).is_file() for p in named.values())
