"""A stage whose settings changed loses the outputs of the old settings before it runs: a rerun that fails
leaves no dataset that contradicts its recipe, a kill halfway leaves nothing readable, and the tile cache is
never touched."""

from __future__ import annotations

import shutil
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import pytest

from pipeline.base.errors import DatasetError
from pipeline.frozen.dataset import Dataset
from pipeline.frozen.manifests import MANIFEST, read_manifest
from pipeline.jobs.ledger import Ledger
from pipeline.jobs.runner import Pipeline, StageReport
from pipeline.jobs.stage import CACHE
from pipeline.recipe import load_recipe
from pipeline.stages import all_stages
from pipeline.stages.filter import SUMMARY_FILE
from tests.conftest import kluuvi_recipe
from tests.flaky_server import FlakyTileServer
from tests.test_runner import fetch_stages, snapshot_files, url_recipe

UNCHANGED = ("viewpoints", "fetch", "classify", "occupancy", "previews", CACHE)
"""What ``occupancy.min_fraction`` does not shape: the stages before the filter, the previews, the cache."""
NOTHING_KEPT = "min_fraction = 1.0"
"""No 60 m map of Kluuvi is wholly occupied: the filter keeps none, and the shards stage fails."""


def files(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (relative path -> bytes), the ledger and the lock left out."""
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and not p.name.startswith(("ledger.sqlite", ".lock"))
    }


def under(snapshot: dict[str, bytes], folders: tuple[str, ...]) -> dict[str, bytes]:
    return {k: v for k, v in snapshot.items() if Path(k).parts[0] in folders}


def fingerprints_recorded(city_dir: Path) -> dict[str, set[str]]:
    with sqlite3.connect(city_dir / "ledger.sqlite") as db:
        rows = db.execute("SELECT DISTINCT stage, fingerprint FROM items").fetchall()
    recorded: dict[str, set[str]] = {}
    for stage, fingerprint in rows:
        recorded.setdefault(stage, set()).add(fingerprint)
    return recorded


@dataclass(frozen=True)
class FailedRerun:
    city_dir: Path
    fresh: dict[str, bytes]
    """The files of the fresh build the copy was taken from."""
    pipeline: Pipeline
    reports: dict[str, StageReport]


def copy_of_kluuvi(dataset: Dataset, data_dir: Path) -> Path:
    """A copy of the session's Kluuvi build (``data/kluuvi``) under ``data_dir``; its city folder."""
    city_dir = data_dir / "kluuvi"
    shutil.copytree(dataset.shard_dirs[0].parent, city_dir)
    return city_dir


@pytest.fixture(scope="module")
def failed_rerun(kluuvi_dataset: Dataset, tmp_path_factory: pytest.TempPathFactory) -> FailedRerun:
    """The Kluuvi build rerun with a filter that keeps no map (read-only: tests copy it to change it)."""
    tmp = tmp_path_factory.mktemp("failed-rerun")
    city_dir = copy_of_kluuvi(kluuvi_dataset, tmp / "data")
    fresh = files(city_dir)
    pipeline = Pipeline(load_recipe(kluuvi_recipe(tmp, occupancy=NOTHING_KEPT)), all_stages(), tmp / "data")
    reports = {r.stage: r for r in pipeline.run(jobs=1, progress=False)}
    return FailedRerun(city_dir, fresh, pipeline, reports)


def test_a_rerun_whose_shards_fail_leaves_no_dataset_of_the_old_settings(failed_rerun: FailedRerun) -> None:
    city_dir = failed_rerun.city_dir
    (failure,) = failed_rerun.reports["shards"].failed
    assert "no map has an episode" in failure.reason
    with pytest.raises(DatasetError, match="no readable manifest"):
        Dataset([city_dir / "shards"])
    # Nothing made with the old filter is left to read: no pairs, shards, card, splits or browser.
    left = files(city_dir)
    assert under(left, ("pairs", "shards", "splits", "browser")) == {}
    assert b'"min_fraction": 1.0' in left[f"filter/{SUMMARY_FILE}"]
    # What the setting does not shape is kept byte for byte, the tile cache included ...
    assert under(left, UNCHANGED) == under(failed_rerun.fresh, UNCHANGED)
    # ... and the ledger holds records of today's settings only.
    current = failed_rerun.pipeline.fingerprints
    assert fingerprints_recorded(city_dir) == {
        stage: {current[stage]} for stage in (*UNCHANGED[:-1], "filter", "shards")
    }


def test_a_rerun_that_succeeds_after_it_gives_the_fresh_build(
    failed_rerun: FailedRerun, tmp_path: Path
) -> None:
    shutil.copytree(failed_rerun.city_dir, tmp_path / "data" / "kluuvi")
    pipeline = Pipeline(load_recipe(kluuvi_recipe(tmp_path)), all_stages(), tmp_path / "data")
    assert all(not r.failed for r in pipeline.run(jobs=1, progress=False))
    assert files(pipeline.city_dir) == failed_rerun.fresh


class Killed(BaseException):
    """The process dies here (nothing after it runs but ``finally`` blocks)."""


def test_a_kill_while_old_outputs_are_removed_takes_the_manifest_first_and_the_next_run_finishes(
    kluuvi_dataset: Dataset, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    city_dir = copy_of_kluuvi(kluuvi_dataset, tmp_path / "data")
    recipe_file = kluuvi_recipe(tmp_path)
    recipe_file.write_text(recipe_file.read_text() + "[shards]\nmax_shard_mib = 0.01\n")
    pipeline = Pipeline(load_recipe(recipe_file), all_stages(), tmp_path / "data")
    removed: list[Path] = []
    unlink = Path.unlink

    def killed_after_the_first(path: Path, missing_ok: bool = False) -> None:
        if removed:
            raise Killed
        removed.append(path)
        unlink(path, missing_ok=missing_ok)

    monkeypatch.setattr(Path, "unlink", killed_after_the_first)
    with pytest.raises(Killed):
        pipeline.run(stages=["shards"], jobs=1, progress=False)
    monkeypatch.undo()
    assert removed == [city_dir / "shards" / MANIFEST]
    assert list((city_dir / "shards").glob("*.parquet"))  # the kill left these, unreadable without it
    with pytest.raises(DatasetError):
        Dataset([city_dir / "shards"])

    (shards,) = pipeline.run(stages=["shards"], jobs=1, progress=False)
    assert (shards.completed, shards.failed) == (1, [])
    manifest = read_manifest(city_dir / "shards")
    assert manifest["settings"]["shards"]["max_shard_mib"] == 0.01
    assert sorted(p.name for p in (city_dir / "shards").glob("*.parquet")) == sorted(
        s["file"] for s in manifest["shards"]
    )
    # The splits and the card of the old shards went with them, though neither stage ran.
    assert under(files(city_dir), ("splits", "browser")) == {}
    assert not (city_dir / "shards" / "README.md").exists()


def test_a_new_tile_source_that_fails_leaves_no_snapshot_of_the_old_one_and_keeps_the_cache(
    tmp_path: Path, server: FlakyTileServer
) -> None:
    data = tmp_path / "data"
    pipeline = Pipeline(url_recipe(tmp_path, server.url_template), fetch_stages(), data)
    pipeline.run(jobs=1, progress=False)
    snapshots, cache = snapshot_files(pipeline.city_dir), files(pipeline.city_dir / CACHE)
    assert len(snapshots) == 12 and cache

    down = "http://127.0.0.1:9/{z}/{x}/{y}.png"  # the discard port: every connection is refused
    _, fetch = Pipeline(url_recipe(tmp_path, down), fetch_stages(), data).run(jobs=1, progress=False)
    assert len(fetch.failed) == 6 and not any((pipeline.city_dir / "fetch").iterdir())
    assert files(pipeline.city_dir / CACHE) == cache

    requests = sum(server.requests.values())
    _, fetch = pipeline.run(jobs=1, progress=False)  # back to the first source: all from the cache
    assert (fetch.completed, fetch.failed) == (6, [])
    assert sum(server.requests.values()) == requests and snapshot_files(pipeline.city_dir) == snapshots


def test_old_records_never_take_a_file_that_todays_settings_recorded_nor_the_cache(
    tmp_path: Path, server: FlakyTileServer
) -> None:
    """A record of other settings that names files still in use (a ledger of an older version could hold
    one) loses only what is its own."""
    pipeline = Pipeline(url_recipe(tmp_path, server.url_template), fetch_stages(), tmp_path / "data")
    pipeline.run(jobs=1, progress=False)
    snapshots, cache = snapshot_files(pipeline.city_dir), files(pipeline.city_dir / CACHE)
    own = pipeline.city_dir / "fetch" / "r0009c0009.png"
    own.write_bytes(b"a snapshot of other settings")
    shared = ["fetch/r0000c0000.png", f"{CACHE}/{next(iter(cache))}", "../outside.png"]
    (tmp_path / "data" / "outside.png").write_bytes(b"not the city's")
    ledger = Ledger(pipeline.city_dir / "ledger.sqlite")
    ledger.record_done("fetch", "r0009c0009", "0123456789abcdef", ["fetch/r0009c0009.png", *shared])
    ledger.close()

    _, fetch = pipeline.run(jobs=1, progress=False)
    assert (fetch.skipped, fetch.completed) == (6, 0) and not own.exists()
    assert snapshot_files(pipeline.city_dir) == snapshots and files(pipeline.city_dir / CACHE) == cache
    assert (tmp_path / "data" / "outside.png").exists()
    assert fingerprints_recorded(pipeline.city_dir)["fetch"] == {pipeline.fingerprints["fetch"]}
