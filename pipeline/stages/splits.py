"""Stage ``splits``: train / val / test / reserved labels for the city's episodes, a table of its own.

Counts are episodes (integers) or fractions (floats) of the episodes the counts leave; a recipe's default
is 0.8 / 0.1 / 0.1, the paper uses 60 000 / 500 / 1 000 and reserves the rest, ``make train-data`` asks for
test 1 000, val 300 and the rest (1.0) for train. By map (the default), whole maps are dealt in a seeded
order, test first, then val, then train, each until it holds its count, so no map is in two splits; by
episode, episodes are dealt one by one, as in the paper. With ``stratify = "city"`` each city's units are
dealt apart, by its own fractions, and ``max_city_share`` caps any city's part of test and val; the cities
of ``hold_out`` are labelled ``unseen`` whole, and ``--fresh-from`` keeps a retired table's test maps out
of the test split (``make train-data`` does all three). Only the splits folder is written: redrawing splits
(another seed, other counts, or several cities with ``python -m pipeline splits``) never touches the shards.
Both the stage and the command draw through :func:`make_splits`, which writes the table and then its
manifest (``splits.json``: the shards' manifest sha256s, the settings, the counts and the labels' hash; by
:func:`~pipeline.frozen.splits_tables.write_splits`),
which :class:`~pipeline.frozen.dataset.Dataset` checks the table against on open.
"""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from pipeline.base.atomic import file_sha256
from pipeline.base.errors import PipelineError
from pipeline.frozen.dataset import city_of
from pipeline.frozen.manifests import (
    MANIFEST,
    SPLITS_FILE,
    drawn_from,
    read_manifest,
    read_splits,
    splits_manifest_path,
)
from pipeline.frozen.splits_tables import COUNTS_FILE, set_aside, write_splits
from pipeline.jobs.stage import Stage, StageContext
from pipeline.recipe import Recipe
from pipeline.recipe.settings import SplitSettings
from pipeline.stages.shards import ShardsStage

DEAL_ORDER = ("test", "val", "train")


def target_counts(settings: SplitSettings, n_episodes: int) -> dict[str, int]:
    """Episodes wanted per split. Counts are taken first; fractions share the episodes the counts leave, by
    largest remainder, so that ``test = 1000, val = 300, train = 1.0`` gives train the rest and fractions
    that add up to at most 1 never ask for more than there are. Refuses counts that do."""
    counts = {
        split: int(getattr(settings, split))
        for split in DEAL_ORDER
        if isinstance(getattr(settings, split), int)
    }
    if sum(counts.values()) > n_episodes:
        asked = ", ".join(f"{k} {v}" for k, v in counts.items())
        raise PipelineError(
            f"splits ask for {sum(counts.values())} episodes ({asked}) but the dataset has {n_episodes}; "
            "give smaller counts or fractions (e.g. train = 0.8)"
        )
    left = n_episodes - sum(counts.values())
    fractions = {split: getattr(settings, split) for split in DEAL_ORDER if split not in counts}
    exact = {split: fraction * left for split, fraction in fractions.items()}
    shares = {split: int(value) for split, value in exact.items()}
    leftover = round(sum(exact.values())) - sum(shares.values())
    for split in sorted(exact, key=lambda k: exact[k] - shares[k], reverse=True)[:leftover]:
        shares[split] += 1
    return {split: counts.get(split, shares.get(split, 0)) for split in DEAL_ORDER}


def assign_splits(
    episode_ids: Sequence[str],
    map_ids: Sequence[str],
    settings: SplitSettings,
    not_for_test: frozenset[str] = frozenset(),
) -> dict[str, str]:
    """Episode id -> split, deterministic in the seed and the set of episodes (not their order).

    Episode ids are ``city/map/pair``. The cities of ``settings.hold_out`` are ``unseen`` whole; those of
    ``settings.leave_out`` have their train and val ``reserved``; the maps in ``not_for_test`` (a retired
    test split's) are dealt to val and train only."""
    order = np.argsort(np.array(episode_ids, dtype=object), kind="stable")
    episodes = [episode_ids[i] for i in order]
    maps = [map_ids[i] for i in order]
    labels = dict.fromkeys(episodes, "reserved")
    cities = {city_of(e) for e in episodes}
    for key in ("hold_out", "leave_out"):
        unknown = sorted(set(getattr(settings, key)) - cities)
        if unknown:
            raise PipelineError(f"{key} names {', '.join(unknown)}, which the shards do not hold")
    by_city: dict[str, list[int]] = {}
    for i, episode in enumerate(episodes):
        city = city_of(episode)
        if city in settings.hold_out:
            labels[episode] = "unseen"
        else:
            by_city.setdefault(city if settings.stratify == "city" else "", []).append(i)
    groups = {
        city: _units([episodes[i] for i in rows], [maps[i] for i in rows], settings.group_by)
        for city, rows in by_city.items()
    }
    wanted = {city: target_counts(settings, sum(len(u) for u, _ in units)) for city, units in groups.items()}
    if settings.max_city_share < 1:
        for split in ("test", "val"):
            _cap_shares(wanted, split, settings.max_city_share)
    for city, units in sorted(groups.items()):
        rng = np.random.default_rng(settings.seed if not city else [settings.seed, zlib.crc32(city.encode())])
        dealt = [units[i] for i in rng.permutation(len(units))]
        for split in DEAL_ORDER:
            have, left = 0, []
            for unit, map_id in dealt:
                if have >= wanted[city][split] or (split == "test" and map_id in not_for_test):
                    left.append((unit, map_id))
                    continue
                for episode in unit:
                    labels[episode] = split
                have += len(unit)
            dealt = left  # whole maps that ran out leave the last split dealt what there is
    return set_aside(labels, settings.leave_out)  # after the deal, which is therefore the table without them


def _units(episodes: list[str], maps: list[str], group_by: str) -> list[tuple[list[str], str]]:
    """What is dealt whole, each with its map: a map's episodes, or one episode."""
    if group_by != "map":
        return [([e], m) for e, m in zip(episodes, maps, strict=True)]
    by_map: dict[str, list[str]] = {}
    for episode, map_id in zip(episodes, maps, strict=True):
        by_map.setdefault(map_id, []).append(episode)
    return [(by_map[m], m) for m in sorted(by_map)]


def _cap_shares(wanted: dict[str, dict[str, int]], split: str, share: float) -> None:
    """Lower the largest cities' counts of ``split`` (``share`` < 1) until none is above ``share`` of the
    split; what they give up goes to train."""
    for city in sorted(wanted, key=lambda c: wanted[c][split], reverse=True):
        others = sum(w[split] for c, w in wanted.items() if c != city)
        most = int(share * others / (1 - share))  # most / (most + others) <= share
        if wanted[city][split] > most:
            wanted[city]["train"] += wanted[city][split] - most
            wanted[city][split] = most


def dataset_episodes(shard_dirs: Sequence[Path]) -> tuple[list[str], list[str], list[dict[str, str]]]:
    """Episode and map ids of the datasets in ``shard_dirs`` (manifests verified), and each folder as a
    splits manifest names it (:func:`~pipeline.frozen.manifests.drawn_from`)."""
    episode_ids: list[str] = []
    map_ids: list[str] = []
    sources = []
    for directory in shard_dirs:
        manifest = read_manifest(directory)
        sources.append(drawn_from(directory, manifest))
        for shard in manifest["shards"]:
            if shard["table"] == "episodes":
                table = pq.read_table(directory / shard["file"], columns=["episode_id", "map_id"])
                episode_ids += table["episode_id"].to_pylist()
                map_ids += table["map_id"].to_pylist()
    return episode_ids, map_ids, sources


def make_splits(
    shard_dirs: Sequence[Path], settings: SplitSettings, out: Path, fresh_from: Path | None = None
) -> dict[str, Any]:
    """Draw splits over one or more cities' shards and write the table ``out`` with its manifest and
    counts beside it (shards are only read); return the manifest. ``fresh_from``: a retired splits table
    whose test maps this one's test may not hold (a test no decision has seen), named in the manifest."""
    episode_ids, map_ids, sources = dataset_episodes(shard_dirs)
    map_of = dict(zip(episode_ids, map_ids, strict=True))
    retired: dict[str, Any] = {}
    test_maps: set[str] = set()
    if fresh_from is not None:  # checked as any table is: drawn from these shards, untouched since
        split_of, old = read_splits(fresh_from, shard_dirs, [read_manifest(d) for d in shard_dirs])
        test_maps = {map_of[e] for e, split in split_of.items() if split == "test"}
        retired = {
            "table": str(fresh_from),
            "splits_sha256": old["splits_sha256"],
            "test_maps": len(test_maps),
        }
    labels = assign_splits(episode_ids, map_ids, settings, frozenset(test_maps))
    return write_splits(out, labels, map_of, settings, sources, retired)


class SplitsStage(Stage):
    """One item: the splits of the city's dataset."""

    name = "splits"
    version = 2  # 2: the table's manifest (splits.json) beside it
    upstream = (ShardsStage.name,)

    def settings(self, recipe: Recipe) -> dict[str, Any]:
        return dataclasses.asdict(recipe.splits)

    def items(self, ctx: StageContext) -> dict[str, Any]:
        if not ctx.upstream_done[ShardsStage.name]:
            return {}
        # Redrawn whenever the shards change: their manifest is the input.
        return {"splits": file_sha256(ctx.stage_dir(ShardsStage.name) / MANIFEST)}

    def run_item(self, ctx: StageContext, env: Any, item: str, payload: Any) -> list[Path]:
        table = ctx.stage_dir(self.name) / SPLITS_FILE
        make_splits([ctx.stage_dir(ShardsStage.name)], ctx.recipe.splits, table)
        return [table, splits_manifest_path(table), table.parent / COUNTS_FILE]
