"""Splits tables as files: one written with its manifest and counts, and a table with a city left out.

A splits table is the frozen dataset's other half (:class:`~pipeline.frozen.dataset.Dataset` checks it
against its manifest on open). Drawing one is the ``splits`` stage's job (:mod:`pipeline.stages.splits`);
writing it, and deriving from a drawn one the table with one city's train and val episodes set aside (the
leave-one-city-out measurement, which ``make reproduce`` derives for each city it leaves out), is this
module's, so that ``hmp`` can do the latter from the floor it may import.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import __version__
from pipeline.base import atomic
from pipeline.base.atomic import file_sha256
from pipeline.base.errors import DatasetError, PipelineError
from pipeline.frozen.dataset import SPLITS_SCHEMA, city_of
from pipeline.frozen.manifests import (
    SPLITS,
    SPLITS_SCHEMA_VERSION,
    read_manifest,
    read_splits,
    splits_hash,
    splits_manifest_path,
)
from pipeline.recipe.settings import SplitSettings

COUNTS_FILE = "counts.json"
"""Beside the table: its cities, settings and counts per split (what the dataset cards show)."""


def set_aside(labels: dict[str, str], cities: Sequence[str]) -> dict[str, str]:
    """``labels`` with the train and val episodes of ``cities`` ``reserved`` and every other label kept:
    a network trained on the result never sees those cities, and every other choice is the table's."""
    left_out = set(cities)
    return {
        episode: "reserved" if split in ("train", "val") and city_of(episode) in left_out else split
        for episode, split in labels.items()
    }


def write_splits(
    path: Path,
    labels: dict[str, str],
    map_of: dict[str, str],
    settings: SplitSettings,
    sources: Sequence[dict[str, str]],
    fresh_from: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write the splits table, then its manifest and counts, each atomically (a kill in between leaves a
    table its manifest refuses, never one it vouches for); return the manifest."""
    ids = sorted(labels)
    table = pa.Table.from_pydict(
        {"episode_id": ids, "map_id": [map_of[e] for e in ids], "split": [labels[e] for e in ids]},
        schema=SPLITS_SCHEMA,
    )
    with atomic.atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    counts = dict.fromkeys(SPLITS, 0)
    for split in labels.values():
        counts[split] += 1
    manifest = {
        "schema_version": SPLITS_SCHEMA_VERSION,
        "code_version": __version__,
        "table": path.name,
        "splits_sha256": splits_hash(labels),
        "file_sha256": file_sha256(path),
        "counts": counts,
        "settings": dataclasses.asdict(settings),
        "shards": list(sources),
        **({"fresh_from": fresh_from} if fresh_from else {}),
    }
    atomic.write_json(splits_manifest_path(path), manifest)
    cities = [s["city"] for s in sources]
    atomic.write_json(
        path.parent / COUNTS_FILE, {"cities": cities, "settings": manifest["settings"], "episodes": counts}
    )
    return manifest


def leave_city_out(table: Path, shard_dirs: Sequence[Path], city: str, out: Path) -> dict[str, Any]:
    """The splits table ``table`` (drawn from ``shard_dirs``) with ``city``'s train and val episodes
    ``reserved``, written to ``out`` unless it holds that table already; its manifest. The labels are those
    ``python -m pipeline splits … --leave-out city`` draws with ``table``'s settings (the set-aside comes
    after the deal), so a network trained on it differs from one trained on ``table`` by the city alone."""
    manifests = [read_manifest(d) for d in shard_dirs]
    labels, manifest = read_splits(table, shard_dirs, manifests)
    if city not in {city_of(e) for e in labels}:
        raise PipelineError(f"{table} holds no episode of {city}, so it cannot be left out")
    drawn: dict[str, Any] = {
        key: tuple(value) if isinstance(value, list) else value for key, value in manifest["settings"].items()
    }
    if city in drawn.get("hold_out", ()):
        raise PipelineError(f"{city} is held out of {table} whole already (unseen): it cannot be left out")
    settings = SplitSettings(**{**drawn, "leave_out": (city,)})
    without = set_aside(labels, (city,))
    if out.exists():
        try:
            held = read_splits(out, shard_dirs, manifests)[1]
            if held["splits_sha256"] == splits_hash(without):
                return held
        except DatasetError:
            pass  # derived, so a damaged or stale one is simply written again
    table_of = pq.read_table(table, columns=["episode_id", "map_id"]).to_pydict()
    map_of = dict(zip(table_of["episode_id"], table_of["map_id"], strict=True))
    return write_splits(out, without, map_of, settings, manifest["shards"], manifest.get("fresh_from"))
