"""Stage ``shards``: every map with episodes and every episode, frozen into Parquet shards with a manifest.

One item for the whole city: its inputs are the set of maps with pairs, so when that set changes (a map
that failed is done now) the shards are written again. Shards are cut when they reach ``max_shard_mib``;
ordinary columns are zstd-compressed by Parquet, the grid column holds per-map zstd blobs and is stored as
is. The manifest records the schema version, row counts, the recipe's settings, the code version and the
sha256 of every shard; shards no longer listed are removed after the new manifest is in place.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import __version__
from pipeline.base import atomic
from pipeline.base.atomic import file_sha256
from pipeline.base.errors import StageError
from pipeline.base.images import read_json, read_occupancy
from pipeline.frozen.dataset import EPISODES_SCHEMA, MAPS_SCHEMA, cell_to_metres, encode_grid
from pipeline.frozen.manifests import MANIFEST, SCHEMA_VERSION
from pipeline.jobs.stage import Stage, StageContext
from pipeline.recipe import Recipe
from pipeline.semantics.palette import SemanticClass
from pipeline.stages.classify import ClassifyStage
from pipeline.stages.occupancy import OccupancyStage
from pipeline.stages.pairs import PairsStage, load_episodes

MIB = 1 << 20


def map_row(ctx: StageContext, map_id: str) -> dict[str, Any]:
    """The maps-table row of one map."""
    occupancy_meta = read_json(ctx.stage_dir(OccupancyStage.name) / f"{map_id}.json")
    shares = read_json(ctx.stage_dir(ClassifyStage.name) / f"{map_id}.json")["class_shares"]
    occupied = read_occupancy(ctx.stage_dir(OccupancyStage.name) / f"{map_id}.png")
    bbox = occupancy_meta["bbox_wgs84"]
    return {
        "map_id": f"{ctx.recipe.name}/{map_id}",
        "city": ctx.recipe.name,
        "center_lat": occupancy_meta["center"]["lat"],
        "center_lon": occupancy_meta["center"]["lon"],
        "bbox_west": bbox["west"],
        "bbox_south": bbox["south"],
        "bbox_east": bbox["east"],
        "bbox_north": bbox["north"],
        "zoom": ctx.recipe.tiles.zoom,
        "resolution_m": occupancy_meta["resolution_m"],
        "height": occupied.shape[0],
        "width": occupied.shape[1],
        "occupancy_fraction": occupancy_meta["occupancy_fraction"],
        # Sidecars written before 2026-12-18 are keyed by label; the same shares either way.
        "class_shares": {c.key: shares[c.key if c.key in shares else c.label] for c in SemanticClass},
        "grid": encode_grid(occupied),
    }


def episode_rows(ctx: StageContext, map_id: str, height: int, resolution_m: float) -> list[dict[str, Any]]:
    """The episodes-table rows of one map."""
    rows = []
    for index, episode in enumerate(load_episodes(ctx.stage_dir(PairsStage.name), map_id)):
        (sr, sc), (gr, gc) = episode.start, episode.goal
        sx, sy = cell_to_metres(sr, sc, height, resolution_m)
        gx, gy = cell_to_metres(gr, gc, height, resolution_m)
        rows.append(
            {
                "episode_id": f"{ctx.recipe.name}/{map_id}/{index}",
                "map_id": f"{ctx.recipe.name}/{map_id}",
                "city": ctx.recipe.name,
                "start_row": sr,
                "start_col": sc,
                "goal_row": gr,
                "goal_col": gc,
                "start_x_m": sx,
                "start_y_m": sy,
                "goal_x_m": gx,
                "goal_y_m": gy,
                "path": episode.path.tolist(),
                "path_length_m": episode.path_cells * resolution_m,
                "euclidean_m": float(np.hypot(gx - sx, gy - sy)),
            }
        )
    return rows


Row = dict[str, Any]


def _batches(rows: Iterator[Row], size_of: Callable[[Row], int], limit_bytes: float) -> Iterator[list[Row]]:
    """Rows in batches of at most about ``limit_bytes`` (one shard each)."""
    batch: list[dict[str, Any]] = []
    used = 0
    for row in rows:
        batch.append(row)
        used += size_of(row)
        if used >= limit_bytes:
            yield batch
            batch, used = [], 0
    if batch:
        yield batch


def write_shard(path: Path, rows: list[dict[str, Any]], schema: pa.Schema, row_group: int) -> dict[str, Any]:
    """Write one Parquet shard atomically and describe it for the manifest."""
    table = pa.Table.from_pylist(rows, schema=schema)
    compression = {name: ("none" if name == "grid" else "zstd") for name in schema.names}
    with atomic.atomic_path(path) as tmp:
        pq.write_table(table, tmp, row_group_size=row_group, compression=compression, use_dictionary=["city"])
    return {
        "file": path.name,
        "table": path.name.split("-")[0],
        "rows": len(rows),
        "bytes": path.stat().st_size,
        "sha256": file_sha256(path),
    }


class ShardsStage(Stage):
    """``shards/{maps,episodes}-NNNNN.parquet`` and ``shards/manifest.json``."""

    name = "shards"
    upstream = (PairsStage.name,)

    def settings(self, recipe: Recipe) -> dict[str, Any]:
        return {"schema_version": SCHEMA_VERSION, **dataclasses.asdict(recipe.shards)}

    def items(self, ctx: StageContext) -> dict[str, Any]:
        pairs = ctx.stage_dir(PairsStage.name)
        maps = tuple(
            m
            for m in sorted(ctx.upstream_done[PairsStage.name])
            if read_json(pairs / f"{m}.json")["episodes"]
        )
        return {"dataset": maps}

    def run_item(self, ctx: StageContext, env: Any, item: str, payload: tuple[str, ...]) -> list[Path]:
        if not payload:
            raise StageError(
                "no map has an episode (see filter/summary.json and pairs/*.json): nothing to shard"
            )
        settings = ctx.recipe.shards
        out = ctx.stage_dir(self.name)
        limit = settings.max_shard_mib * MIB
        shards, episodes_total = [], []
        maps = (map_row(ctx, m) for m in payload)
        for n, batch in enumerate(_batches(maps, lambda r: len(r["grid"]) + 256, limit)):
            shards.append(
                write_shard(out / f"maps-{n:05d}.parquet", batch, MAPS_SCHEMA, settings.maps_per_row_group)
            )
            for row in batch:
                episodes_total.extend(
                    episode_rows(ctx, row["map_id"].split("/", 1)[1], row["height"], row["resolution_m"])
                )
        for n, batch in enumerate(_batches(iter(episodes_total), lambda r: 8 * len(r["path"]) + 256, limit)):
            shards.append(
                write_shard(
                    out / f"episodes-{n:05d}.parquet", batch, EPISODES_SCHEMA, settings.episodes_per_row_group
                )
            )
        manifest = {
            "schema_version": SCHEMA_VERSION,
            "code_version": __version__,
            "city": ctx.recipe.name,
            "counts": {"maps": len(payload), "episodes": len(episodes_total)},
            "settings": _recipe_settings(ctx.recipe),
            "shards": shards,
        }
        atomic.write_json(out / MANIFEST, manifest)
        listed = {s["file"] for s in shards}
        for stale in out.glob("*.parquet"):
            if stale.name not in listed:
                stale.unlink()
        return [out / MANIFEST, *(out / s["file"] for s in shards)]


def _recipe_settings(recipe: Recipe) -> dict[str, Any]:
    """The recipe as it shaped this dataset: its path (this machine's) and its limits (guards against
    runaway recipes, which shape nothing) dropped, so that raising a limit leaves the manifest as it was."""
    settings = {}
    for field in dataclasses.fields(recipe):
        if field.name in ("path", "limits"):
            continue
        value = getattr(recipe, field.name)
        is_table = dataclasses.is_dataclass(value) and not isinstance(value, type)
        settings[field.name] = dataclasses.asdict(value) if is_table else value
    return settings
