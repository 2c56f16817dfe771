"""Stage ``card``: ``shards/README.md``, the dataset card: counts at every step, histograms of occupancy
fractions and path lengths, and a few episodes drawn on their maps (like the paper's A* figure)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from pipeline.base import atomic
from pipeline.base.atomic import file_sha256
from pipeline.base.errors import StageError
from pipeline.base.images import read_json, read_png, write_png
from pipeline.frozen.dataset import Dataset, EpisodeRecord
from pipeline.frozen.manifests import MANIFEST, SPLITS_FILE
from pipeline.jobs.stage import Stage, StageContext
from pipeline.recipe import Recipe
from pipeline.stages.browser import write_browser
from pipeline.stages.classify import ClassifyStage
from pipeline.stages.filter import SUMMARY_FILE, FilterStage
from pipeline.stages.pairs import PairsStage
from pipeline.stages.previews import draw_episode
from pipeline.stages.shards import ShardsStage
from pipeline.stages.splits import SplitsStage
from pipeline.stages.viewpoints import GRID_FILE, ViewpointsStage

CARD = "README.md"
PICTURES = "card"
"""The card's pictures: ``shards/card/`` beside the card."""
BROWSER = "browser/index.html"
"""The dataset browser (:mod:`pipeline.browser`), relative to the city's folder."""
EPISODE_PREVIEWS = 4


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


def _histogram(values: list[float], title: str, xlabel: str, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(5, 3), dpi=100)
    ax.hist(values, bins=20, color="#4a7ab0", edgecolor="white")
    ax.set(title=title, xlabel=xlabel, ylabel="count")
    fig.tight_layout()
    with atomic.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


class CardStage(Stage):
    """One item: the card."""

    name = "card"
    upstream = (SplitsStage.name,)

    def settings(self, recipe: Recipe) -> dict[str, Any]:
        return {"episode_previews": EPISODE_PREVIEWS}

    def items(self, ctx: StageContext) -> dict[str, Any]:
        if not ctx.upstream_done[SplitsStage.name]:
            return {}
        shards, splits = ctx.stage_dir(ShardsStage.name), ctx.stage_dir(SplitsStage.name)
        # Redrawn when the dataset, the splits or any count of the steps before them changes.
        counts = tuple(sorted(step_counts(ctx.city_dir).items()))
        return {"card": (file_sha256(shards / MANIFEST), file_sha256(splits / SPLITS_FILE), counts)}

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
    pictures = []
    for episode in shown:
        name = episode.episode_id.replace("/", "_") + ".png"
        raster = ctx.stage_dir(ClassifyStage.name) / f"{episode.map.map_id.rsplit('/', 1)[-1]}.png"
        classes = read_png(raster, colour=False) if raster.exists() else None
        pictures.append(write_png(out / name, draw_episode(episode, classes)))
    card = _card_text(ctx.recipe, counts, splits, shown, dataset.manifests[0])
    atomic.write_bytes(shards / CARD, card.encode())
    written = [shards / CARD, out / "occupancy.png", out / "paths.png", *pictures]
    if browser:
        written += write_browser(ctx.city_dir, dataset, f"{ctx.recipe.name}: {ctx.recipe.description}")
    return written


def _card_text(
    recipe: Recipe,
    counts: dict[str, int],
    splits: dict,
    shown: list[EpisodeRecord],
    manifest: dict,
) -> str:
    rel = Path(PICTURES)
    box = recipe.bbox()
    lines = [
        f"# Dataset card: {recipe.name}",
        "",
        recipe.description,
        "",
        f"Region {box.west}, {box.south} - {box.east}, {box.north} "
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
        "A* paths (blue) from start (green) to goal (red) on the occupancy grid (dark = occupied):",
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
