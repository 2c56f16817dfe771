"""Stage ``card``: ``shards/README.md``, the dataset card: counts at every step, histograms of occupancy
fractions and path lengths, and a few episodes drawn on their maps (like the paper's A* figure)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from pipeline.base import atomic
from pipeline.base.atomic import file_sha256
from pipeline.base.errors import StageError
from pipeline.base.images import read_json, read_png, write_png
from pipeline.frozen.dataset import Dataset, EpisodeRecord
from pipeline.frozen.manifests import MANIFEST, SPLITS_FILE
from pipeline.jobs.stage import Stage, StageContext
from pipeline.recipe import Recipe
from pipeline.recipe.region import Region
from pipeline.stages.browser import write_browser
from pipeline.stages.classify import ClassifyStage
from pipeline.stages.filter import SUMMARY_FILE, FilterStage
from pipeline.stages.pairs import PairsStage
from pipeline.stages.previews import PreviewsStage, draw_episode, drawn_classes, episode_legend
from pipeline.stages.shards import ShardsStage
from pipeline.stages.splits import SplitsStage
from pipeline.stages.viewpoints import GRID_FILE, ViewpointsStage

CARD = "README.md"
PICTURES = "card"
"""The card's pictures: ``shards/card/`` beside the card."""
BROWSER = "browser/index.html"
"""The dataset browser (:mod:`pipeline.browser`), relative to the city's folder."""
EPISODE_PREVIEWS = 4
EPISODE_PX = 500
"""The side of the card's episode drawings."""
LEGEND = "legend.png"
"""The key to the card's episode drawings, in ``shards/card/``."""
LEGEND_MIN_SHARE = 0.001
"""A class in under 0.1 % of every drawing (a few scattered pixels, mostly antialiased labels classified
on their own) is left out of the legend."""
REGION_DECIMALS = 6
"""Degrees in the card to 6 decimals, about 0.1 m: a cell, where 15 only repeat a float's noise."""


def step_counts(city_dir: Path) -> dict[str, int]:
    """How many items survived each step, from the stages' outputs in ``data/<city>/``."""
    viewpoints = len(read_json(city_dir / ViewpointsStage.name / GRID_FILE)["viewpoints"])
    fetched = len(list((city_dir / "fetch").glob("*.png")))
    summary = read_json(city_dir / FilterStage.name / SUMMARY_FILE)
    pairs = [read_json(p) for p in sorted((city_dir / PairsStage.name).glob("*.json"))]
    manifest = read_json(city_dir / ShardsStage.name / MANIFEST)
    return {
        "viewpoints": viewpoints,
        "fetched": fetched,
        "not fetched (failed)": viewpoints - fetched,
        "classified": len(summary["occupancy_fractions"]),
        "below the minimum occupancy": len(summary["rejected"]),
        "without a valid pair": sum(1 for p in pairs if p["dropped_reason"]),
        "maps": manifest["counts"]["maps"],
        "episodes": manifest["counts"]["episodes"],
    }


def histogram(values: list[float], title: str, xlabel: str) -> Figure:
    """A histogram of ``values`` whose count axis has whole-number ticks: a few maps give counts of 0-2,
    where matplotlib's own ticks would be 0.25 apart."""
    fig, ax = plt.subplots(figsize=(5, 3), dpi=100)
    ax.hist(values, bins=20, color="#4a7ab0", edgecolor="white")
    ax.set(title=title, xlabel=xlabel, ylabel="count")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    fig.tight_layout()
    return fig


def _histogram(values: list[float], title: str, xlabel: str, path: Path) -> None:
    fig = histogram(values, title, xlabel)
    with atomic.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


class CardStage(Stage):
    """One item: the card."""

    name = "card"
    version = 2  # 2: a legend to the drawings, whole-number count ticks, a browser with its pictures inside
    upstream = (SplitsStage.name,)

    def settings(self, recipe: Recipe) -> dict[str, Any]:
        return {"episode_previews": EPISODE_PREVIEWS}

    def items(self, ctx: StageContext) -> dict[str, Any]:
        if not ctx.upstream_done[SplitsStage.name]:
            return {}
        shards, splits = ctx.stage_dir(ShardsStage.name), ctx.stage_dir(SplitsStage.name)
        # Redrawn when the dataset, the splits or any count of the steps before them changes, and when the
        # previews that the browser carries come or go (the previews stage is not upstream of this one).
        counts = tuple(sorted(step_counts(ctx.city_dir).items()))
        previews = tuple(
            sorted((p.name, p.stat().st_size) for p in ctx.stage_dir(PreviewsStage.name).glob("*.png"))
        )
        return {"card": (file_sha256(shards / MANIFEST), file_sha256(splits / SPLITS_FILE), counts, previews)}

    def run_item(self, ctx: StageContext, env: Any, item: str, payload: Any) -> list[Path]:
        return write_card(ctx, browser=True)


def write_card(ctx: StageContext, browser: bool) -> list[Path]:
    """The card (``shards/README.md``) and its pictures, and with ``browser`` the HTML dataset browser, from
    the stages' outputs as they are now (a redraw of the splits is shown at once); the files written."""
    if not (ctx.stage_dir(ShardsStage.name) / MANIFEST).exists():
        raise StageError(f"{ctx.city_dir} has no dataset yet: run `python -m pipeline run {ctx.recipe.name}`")
    shards = ctx.stage_dir(ShardsStage.name)
    splits = read_json(ctx.stage_dir(SplitsStage.name) / "counts.json")
    dataset = Dataset([shards], splits=ctx.stage_dir(SplitsStage.name) / SPLITS_FILE)
    counts = step_counts(ctx.city_dir)
    fractions = list(
        read_json(ctx.stage_dir(FilterStage.name) / SUMMARY_FILE)["occupancy_fractions"].values()
    )
    lengths = dataset.episode_table(["path_length_m"])["path_length_m"].to_pylist()
    out = shards / PICTURES  # inside the dataset's folder, so that a copy of it keeps them
    _histogram(fractions, "Occupied fraction per map", "occupied fraction", out / "occupancy.png")
    _histogram(lengths, "A* path length per episode", "metres", out / "paths.png")
    ids = dataset.episode_ids()  # only the shown episodes are read: 7 000 decoded maps would take 28 GB
    shown = [dataset.episode(e) for e in ids[:: max(1, len(ids) // EPISODE_PREVIEWS)][:EPISODE_PREVIEWS]]
    pictures: list[Path] = []
    class_ids: set[int] = set()  # what the drawings show, for their legend
    grey = False  # a drawing without its class raster shows the occupancy in grey
    for episode in shown:
        name = episode.episode_id.replace("/", "_") + ".png"
        raster = ctx.stage_dir(ClassifyStage.name) / f"{episode.map.map_id.rsplit('/', 1)[-1]}.png"
        classes = read_png(raster, colour=False) if raster.exists() else None
        pictures.append(write_png(out / name, draw_episode(episode, classes, EPISODE_PX)))
        if classes is None:
            grey = True
        else:
            drawn, n = np.unique(drawn_classes(classes, EPISODE_PX), return_counts=True)
            class_ids.update(drawn[n >= LEGEND_MIN_SHARE * n.sum()].tolist())
    occupied = ctx.recipe.occupancy.occupied_ids()
    legend, entries = episode_legend(sorted(class_ids), occupied, grey)
    pictures.append(write_png(out / LEGEND, legend))
    card = _card_text(ctx.recipe, counts, splits, shown, dataset.manifests[0], ", ".join(entries))
    atomic.write_bytes(shards / CARD, card.encode())
    written = [shards / CARD, out / "occupancy.png", out / "paths.png", *pictures]
    if browser:
        written += write_browser(ctx.city_dir, dataset, f"{ctx.recipe.name}: {ctx.recipe.description}")
    return written


def region_text(box: Region) -> str:
    """The region's corners as the card prints them: west, south - east, north to about 0.1 m."""
    west, south, east, north = (round(v, REGION_DECIMALS) for v in (box.west, box.south, box.east, box.north))
    return f"{west}, {south} - {east}, {north}"  # a rounded float prints its shortest digits


def _card_text(
    recipe: Recipe,
    counts: dict[str, int],
    splits: dict,
    shown: list[EpisodeRecord],
    manifest: dict,
    legend: str,
) -> str:
    rel = Path(PICTURES)
    lines = [
        f"# Dataset card: {recipe.name}",
        "",
        recipe.description,
        "",
        f"Region {region_text(recipe.bbox())} "
        f"(WGS84); tiles {recipe.tiles.source} at zoom {recipe.tiles.zoom} ({recipe.tiles.palette}); maps of "
        f"{recipe.snapshot.size_m:g} m at {recipe.snapshot.resolution_m:g} m per cell; occupied: "
        f"{', '.join(recipe.occupancy.occupied)}. Schema version {manifest['schema_version']}.",
        "",
        "## Counts",
        "",
        "| step | count |",
        "|---|---:|",
        *(f"| {k} | {v} |" for k, v in counts.items()),
        *(f"| episodes in {k} | {v} |" for k, v in splits["episodes"].items()),
        "",
        f"Splits: {json.dumps(splits['settings'], sort_keys=True)}.",
        "",
        f"Browse every viewpoint, map and episode in `../{BROWSER}` (open it in a web browser; it works "
        "offline).",
        "",
        "## Distributions",
        "",
        f"![occupied fraction]({rel / 'occupancy.png'}) ![path length]({rel / 'paths.png'})",
        "",
        "## Episodes",
        "",
        "Each episode on its map: the map's semantic classes in the colours of the legend, occupied cells "
        "hatched over them in dark grey, the A* path (blue) from the start (green dot) to the goal (red "
        "dot), and a scale bar where it hides the least of them (nothing, where a corner is free).",
        "",
        f"![legend: {legend}]({rel / LEGEND})",
        "",
        *(
            f"- `{e.episode_id}` ({e.split}): {e.path_length_m:.1f} m, {e.euclidean_m:.1f} m straight\n\n"
            f"  ![{e.episode_id}]({rel / (e.episode_id.replace('/', '_') + '.png')})"
            for e in shown
        ),
        "",
        "## Files",
        "",
        "| shard | rows | bytes | sha256 |",
        "|---|---:|---:|---|",
        *(
            f"| {s['file']} | {s['rows']} | {s['bytes']} | `{s['sha256'][:16]}…` |"
            for s in manifest["shards"]
        ),
        "",
        "Read this folder with `pipeline.frozen.dataset.Dataset([path])`, or as is with pyarrow or duckdb "
        "(any Parquet reader).",
        "",
    ]
    return "\n".join(lines)
