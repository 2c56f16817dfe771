"""Episodes and frozen shards on a small real Helsinki region: the footprint and distance rules, determinism,
the manifest's hashes, splits grouped by map, and the readers (ours, pyarrow, duckdb)."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import duckdb
import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.base.errors import DatasetError, PipelineError
from pipeline.base.images import read_occupancy
from pipeline.base.tables import InvalidSetting
from pipeline.frozen.dataset import Dataset, decode_grid, encode_grid
from pipeline.frozen.manifests import read_manifest
from pipeline.jobs.runner import Pipeline
from pipeline.recipe import load_recipe
from pipeline.recipe.settings import PairsSettings, SplitSettings
from pipeline.stages import all_stages
from pipeline.stages.pairs import NO_FAR_PAIR, NO_FREE_CELL, footprint_free, map_rng, sample_episodes
from pipeline.stages.splits import assign_splits
from tests.conftest import kluuvi_recipe

FOOTPRINT = 20


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Pipeline:
    tmp = tmp_path_factory.mktemp("episodes")
    pipeline = Pipeline(load_recipe(kluuvi_recipe(tmp)), all_stages(), tmp / "data")
    assert all(not r.failed for r in pipeline.run(jobs=2, progress=False))
    return pipeline


@pytest.fixture(scope="module")
def dataset(built: Pipeline) -> Dataset:
    return Dataset([built.city_dir / "shards"], splits=built.city_dir / "splits" / "splits.parquet")


def test_the_footprint_never_touches_an_obstacle(built: Pipeline, dataset: Dataset) -> None:
    assert len(dataset) >= 6
    for episode in dataset.episodes():
        occupied = read_occupancy(built.city_dir / "occupancy" / f"{episode.map.map_id.split('/')[1]}.png")
        assert (occupied == episode.map.occupied).all()
        for r, c in (episode.start, episode.goal):
            square = occupied[
                r - FOOTPRINT // 2 : r + FOOTPRINT // 2, c - FOOTPRINT // 2 : c + FOOTPRINT // 2
            ]
            assert square.shape == (FOOTPRINT, FOOTPRINT) and not square.any()
        # The whole path keeps the footprint clear too: it runs on the footprint-free grid.
        free = footprint_free(occupied, FOOTPRINT)
        assert free[episode.path[:, 0], episode.path[:, 1]].all()


def test_start_and_goal_are_far_apart_and_the_path_is_no_shorter(dataset: Dataset) -> None:
    for episode in dataset.episodes():
        side_m = max(episode.map.occupied.shape) * episode.map.resolution_m
        assert episode.euclidean_m >= 0.75 * side_m - 1e-9
        assert episode.path_length_m >= episode.euclidean_m - 1e-9
        assert tuple(episode.path[0]) == episode.start and tuple(episode.path[-1]) == episode.goal


def test_pairs_are_the_same_whatever_the_worker_count(built: Pipeline, tmp_path: Path) -> None:
    other = Pipeline(load_recipe(kluuvi_recipe(tmp_path)), all_stages(), tmp_path / "data")
    other.run(jobs=1, progress=False)
    for stage in ("pairs", "shards", "splits"):
        for mine in sorted(p for p in (built.city_dir / stage).rglob("*") if p.is_file()):
            theirs = other.city_dir / mine.relative_to(built.city_dir)
            assert theirs.read_bytes() == mine.read_bytes(), f"{stage}/{mine.name} differs"


def test_sampling_depends_only_on_seed_and_map_id() -> None:
    occupied = np.zeros((300, 300), bool)
    occupied[100:200, 100:200] = True
    settings = PairsSettings(max_attempts=20)
    first, _ = sample_episodes(occupied, settings, map_rng(7, "r0001c0002"))
    again, _ = sample_episodes(occupied, settings, map_rng(7, "r0001c0002"))
    other, _ = sample_episodes(occupied, settings, map_rng(7, "r0001c0003"))
    assert [(e.start, e.goal) for e in first] == [(e.start, e.goal) for e in again]
    assert [(e.start, e.goal) for e in first] != [(e.start, e.goal) for e in other]


def test_maps_without_a_valid_pair_are_dropped_with_the_reason() -> None:
    assert sample_episodes(np.ones((100, 100), bool), PairsSettings(), map_rng(0, "m"))[1] == NO_FREE_CELL
    two_rooms = np.ones((300, 300), bool)
    two_rooms[10:60, 10:60] = False  # free, but no other free cell is 0.75 * 300 px away
    assert sample_episodes(two_rooms, PairsSettings(max_attempts=5), map_rng(0, "m"))[1] == NO_FAR_PAIR


@settings(max_examples=50, deadline=None)
@given(st.integers(1, 70), st.integers(1, 70), st.floats(0, 1), st.integers(0, 2**31))
def test_grid_encoding_round_trips(height: int, width: int, density: float, seed: int) -> None:
    grid = np.random.default_rng(seed).random((height, width)) < density
    assert (decode_grid(encode_grid(grid), height, width) == grid).all()


def test_random_access_matches_iteration(dataset: Dataset) -> None:
    for episode in dataset.episodes():
        again = dataset.episode(episode.episode_id)
        assert again.start == episode.start and (again.path == episode.path).all()
    with pytest.raises(DatasetError, match="no episode 'atlantis/r0/0'"):
        dataset.episode("atlantis/r0/0")


def test_the_episode_table_reads_columns_without_maps(dataset: Dataset) -> None:
    table = dataset.episode_table(["episode_id", "path_length_m"])
    assert table.column_names == ["episode_id", "path_length_m"]
    by_id = dict(zip(table["episode_id"].to_pylist(), table["path_length_m"].to_pylist(), strict=True))
    assert by_id == {e.episode_id: e.path_length_m for e in dataset.episodes()}


def test_manifest_refuses_a_tampered_shard(built: Pipeline, tmp_path: Path) -> None:
    copy = tmp_path / "shards"
    shutil.copytree(built.city_dir / "shards", copy)
    manifest = read_manifest(copy)
    assert manifest["counts"]["episodes"] == sum(
        s["rows"] for s in manifest["shards"] if s["table"] == "episodes"
    )
    shard = copy / manifest["shards"][-1]["file"]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="sha256 differs from the manifest"):
        Dataset([copy])
    shard.unlink()
    with pytest.raises(DatasetError, match="missing"):
        Dataset([copy])


def test_splits_group_by_map_and_regenerating_them_leaves_the_shards_alone(built: Pipeline) -> None:
    table = pq.read_table(built.city_dir / "splits" / "splits.parquet").to_pylist()
    split_of_map: dict[str, set[str]] = {}
    for row in table:
        split_of_map.setdefault(row["map_id"], set()).add(row["split"])
    assert all(len(s) == 1 for s in split_of_map.values())  # no map in two splits
    assert {row["split"] for row in table} >= {"train", "test"}
    before = {p.name: p.stat().st_mtime_ns for p in (built.city_dir / "shards").iterdir()}
    ids, maps = [r["episode_id"] for r in table], [r["map_id"] for r in table]
    assert assign_splits(ids, maps, SplitSettings(train=0.5, val=0.25, test=0.25, seed=0)) == {
        r["episode_id"]: r["split"] for r in table
    }
    assert {p.name: p.stat().st_mtime_ns for p in (built.city_dir / "shards").iterdir()} == before


def test_episode_level_splits_hit_their_counts_and_follow_the_seed() -> None:
    ids = [f"c/m{m}/{e}" for m in range(40) for e in range(3)]
    maps = [i.rsplit("/", 1)[0] for i in ids]
    by_episode = SplitSettings(train=100, val=5, test=10, group_by="episode", seed=1)
    labels = assign_splits(ids, maps, by_episode)
    counts = {s: list(labels.values()).count(s) for s in ("train", "val", "test", "reserved")}
    assert counts == {"train": 100, "val": 5, "test": 10, "reserved": 5}
    assert assign_splits(list(reversed(ids)), list(reversed(maps)), by_episode) == labels  # order-free
    assert assign_splits(ids, maps, dataclasses.replace(by_episode, seed=2)) != labels
    with pytest.raises(PipelineError, match=r"ask for 121 episodes .* the dataset has 120"):
        assign_splits(ids, maps, SplitSettings(train=100, val=11, test=10))


def test_duckdb_and_pyarrow_read_the_shards_as_they_are(built: Pipeline, dataset: Dataset) -> None:
    shards = built.city_dir / "shards"
    (episodes,) = duckdb.sql(
        f"SELECT count(*), min(path_length_m) FROM '{shards}/episodes-*.parquet'"
    ).fetchall()
    assert episodes[0] == len(dataset) and episodes[1] > 0
    maps = duckdb.sql(
        f"SELECT m.map_id, m.class_shares.building, e.n FROM '{shards}/maps-*.parquet' m "
        f"JOIN (SELECT map_id, count(*) n FROM '{shards}/episodes-*.parquet' GROUP BY map_id) e "
        "USING (map_id)"
    ).fetchall()
    assert len(maps) == len({e.map.map_id for e in dataset.episodes()}) and all(n >= 1 for *_, n in maps)
    table = pq.read_table(shards / "maps-00000.parquet")
    row = table.slice(0, 1).to_pylist()[0]
    grid = decode_grid(row["grid"], row["height"], row["width"])
    assert grid.mean() == pytest.approx(row["occupancy_fraction"])


def test_the_readmes_decode_of_a_grid_needs_only_pyarrow_and_numpy(built: Pipeline, dataset: Dataset) -> None:
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    snippet = readme.split("A grid decodes without this project")[1].split("```python\n")[1].split("```")[0]
    shards = built.city_dir / "shards"
    scope: dict = {}
    exec(snippet.replace("data/helsinki/shards", str(shards)), scope)  # the README's own code
    first = pq.read_table(shards / "maps-00000.parquet", columns=["map_id"]).column("map_id")[0].as_py()
    expected = next(e.map for e in dataset.episodes() if e.map.map_id == first).occupied
    assert scope["grid"].dtype == bool and np.array_equal(scope["grid"], expected)


def test_the_dataset_card_has_the_counts_and_pictures(built: Pipeline) -> None:
    card = (built.city_dir / "shards" / "README.md").read_text()
    assert "| viewpoints | 4 |" in card and "| episodes |" in card and "episodes in train" in card
    for picture in ("occupancy.png", "paths.png"):  # inside the dataset's folder: a copy keeps them
        assert (
            f"card/{picture}" in card and (built.city_dir / "shards" / "card" / picture).stat().st_size > 1000
        )
    assert "../browser/index.html" in card and (built.city_dir / "browser" / "index.html").exists()


def test_redrawn_splits_show_in_the_card_at_once_and_the_card_command_writes_the_browser(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from pipeline.cli import main

    recipe = kluuvi_recipe(tmp_path)
    pipeline = Pipeline(load_recipe(recipe), all_stages(), tmp_path / "data")
    assert all(not r.failed for r in pipeline.run(jobs=2, progress=False))
    card = pipeline.city_dir / "shards" / "README.md"
    assert '"seed": 0' in card.read_text()
    common = ["--data-dir", str(tmp_path / "data")]
    assert main([*common, "splits", str(recipe), "--seed", "7"]) == 0
    text = card.read_text()
    assert '"seed": 7' in text and '"seed": 0' not in text  # make splits leaves no stale card
    (pipeline.city_dir / "browser").rename(tmp_path / "old-browser")
    capsys.readouterr()
    assert main([*common, "card", str(recipe)]) == 0
    assert capsys.readouterr().out.split() == [str(card)] and not (pipeline.city_dir / "browser").exists()
    assert main([*common, "card", str(recipe), "--html"]) == 0
    page = pipeline.city_dir / "browser" / "index.html"
    assert capsys.readouterr().out.split() == [str(card), str(page)] and "r0000c0000" in page.read_text()
    assert main(["--data-dir", str(tmp_path / "none"), "card", str(recipe)]) == 2
    assert "has no dataset yet" in capsys.readouterr().err


def test_threads_read_shards_safely(tmp_path: Path) -> None:
    """Lockstep episodes share one process's cached readers; concurrent reads of one reader corrupted its
    read cache (``ReadRangeCache did not find matching cache entry``) before reads took turns."""
    import threading

    import pyarrow as pa

    from pipeline.frozen.dataset import _row_group, _Shard

    rng = np.random.default_rng(0)
    blobs = [rng.bytes(20_000) for _ in range(240)]
    path = tmp_path / "maps-00000.parquet"
    pq.write_table(pa.table({"i": np.arange(240), "blob": blobs}), path, row_group_size=1)
    shard, errors = _Shard.of(path), []

    def read(offset: int) -> None:
        try:
            for i in range(480):
                group = (7 * i + offset) % 240
                assert _row_group(shard, group)["blob"][0].as_py() == blobs[group]
        except Exception as exc:  # every thread's failure is the finding
            errors.append(exc)

    threads = [threading.Thread(target=read, args=(k,)) for k in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []


def test_splits_stratified_by_city_give_no_city_more_than_its_cap_of_test_or_val() -> None:
    """A country of 600 episodes beside three towns of 30: dealt apart, each town gives test its 20 %, and
    the country no more than the towns together (a cap of one half), the rest of it going to train."""
    sizes = {"country": 200, "a": 10, "b": 10, "c": 10}  # maps of 3 episodes
    ids = [f"{city}/m{m}/{e}" for city, n in sizes.items() for m in range(n) for e in range(3)]
    maps = [i.rsplit("/", 1)[0] for i in ids]
    settings = SplitSettings(train=0.6, val=0.2, test=0.2, stratify="city", max_city_share=0.5, seed=3)
    labels = assign_splits(ids, maps, settings)
    count = {(e.split("/")[0], s): 0 for e in ids for s in ("train", "val", "test")}
    for episode, split in labels.items():
        count[episode.split("/")[0], split] += 1
    for split in ("test", "val"):
        towns = sum(count[t, split] for t in "abc")
        assert all(count[t, split] == 6 for t in "abc")  # 20 % of each town's 30, in whole maps
        assert count["country", split] <= towns and count["country", split] >= towns - 3
    assert count["country", "train"] == 600 - count["country", "test"] - count["country", "val"]
    assert "reserved" not in labels.values()
    assert assign_splits(list(reversed(ids)), list(reversed(maps)), settings) == labels  # order-free
    unstratified = assign_splits(ids, maps, SplitSettings(train=0.6, val=0.2, test=0.2, seed=3))
    assert sum(1 for e, s in unstratified.items() if s == "test" and e.startswith("country")) > 100
    with pytest.raises(InvalidSetting, match="give val and test as fractions"):
        SplitSettings(test=100, stratify="city")
    with pytest.raises(InvalidSetting, match="only with stratify = 'city'"):
        SplitSettings(max_city_share=0.5)
