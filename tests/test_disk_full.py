"""A full disk stops a run with one line naming the folder and its free space: the items done are kept, the
items that could not be written are not charged as failures, and a later run with space finishes with the
outputs an uninterrupted run gives."""

from __future__ import annotations

import errno
import os
import re
import sqlite3
from pathlib import Path
from typing import Any

import pytest

from pipeline import cli
from pipeline.base import atomic
from pipeline.base.errors import DiskFullError
from pipeline.jobs.runner import Pipeline
from pipeline.jobs.stage import StageContext
from pipeline.stages.fetch import FetchStage
from pipeline.stages.viewpoints import ViewpointsStage
from tests.flaky_server import FlakyTileServer
from tests.test_runner import fetch_stages, snapshot_files, url_recipe

ITEMS = [f"r000{r}c000{c}" for r in range(2) for c in range(3)]
"""The six fetch items of ``url_recipe``, in grid order."""


def message_pattern(city_dir: Path, where: str, kept: int, code: int = errno.ENOSPC) -> str:
    """The one line of a run stopped by ENOSPC (with the disk's free space) or EDQUOT (the quota, without it:
    under a quota the disk's free space would say there is plenty)."""
    full = (
        f"disk quota exceeded for {re.escape(str(city_dir))}"
        if code == errno.EDQUOT
        else rf"no space left on device for {re.escape(str(city_dir))} \([\d.]+ [kMG]B free\)"
    )
    kept_line = rf"{kept} item\(s\) done in this run are kept, free space and run again"
    return rf"{full}: the run stopped {where}; {kept_line}"


def uninterrupted_snapshots(tmp_path: Path, server: FlakyTileServer) -> dict[str, bytes]:
    """The fetch outputs of a run that met no full disk, in a folder of their own."""
    pipeline = Pipeline(url_recipe(tmp_path, server.url_template), fetch_stages(), tmp_path / "uninterrupted")
    pipeline.run(jobs=1, progress=False)
    return snapshot_files(pipeline.city_dir)


def assert_consistent_ledger(pipeline: Pipeline, done: int) -> None:
    """The ledger opens and checks out; ``done`` fetch items are recorded, with their outputs on disk, and
    no failure at all."""
    with sqlite3.connect(pipeline.city_dir / "ledger.sqlite") as db:
        assert db.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        recorded = db.execute(
            "SELECT stage, item, status, outputs FROM items WHERE stage = 'fetch'"
        ).fetchall()
    assert len(recorded) == done and {status for _, _, status, _ in recorded} <= {"done"}
    fetch = {s.stage: s for s in pipeline.status()}["fetch"]
    assert (fetch.done, fetch.failed) == (done, [])
    assert not list(pipeline.city_dir.rglob(f"*{atomic.PARTIAL_SUFFIX}"))


class FullDiskFetch(FetchStage):
    """The fetch stage on a disk that is full from item ``full_from`` on (in grid order): writing those
    snapshots fails with ENOSPC halfway, as a write(2) on a full disk does (or with ``code``: EDQUOT, as
    one past the user's quota does)."""

    def __init__(self, full_from: str, code: int = errno.ENOSPC) -> None:
        self.full_from = full_from
        self.code = code

    def run_item(self, ctx: StageContext, env: Any, item: str, payload: Any) -> list[Path]:
        if item >= self.full_from:
            with atomic.atomic_path(ctx.stage_dir(self.name) / f"{item}.png") as tmp:
                tmp.write_bytes(b"\x89PNG\r\n\x1a\n half a snapshot")
                raise OSError(self.code, os.strerror(self.code), str(tmp))
        return super().run_item(ctx, env, item, payload)


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT], ids=["full-disk", "exceeded-quota"])
def test_items_meeting_a_full_disk_stop_the_run_uncharged_and_a_rerun_finishes_identically(
    tmp_path: Path, server: FlakyTileServer, code: int
) -> None:
    """EDQUOT (the disk has room, the user has none) stops the run as ENOSPC does, and says so."""
    recipe = url_recipe(tmp_path, server.url_template)
    stages = [ViewpointsStage(), FullDiskFetch(full_from="r0001c0000", code=code)]
    full = Pipeline(recipe, stages, tmp_path / "data")
    with pytest.raises(DiskFullError) as raised:
        full.run(jobs=1, progress=False)
    # One line; viewpoints and the first three snapshots are done, then nothing more is dispatched.
    assert re.fullmatch(message_pattern(full.city_dir, "at fetch r0001c0000", 4, code), str(raised.value))
    assert raised.value.quota == (code == errno.EDQUOT)
    assert sorted(p.stem for p in (full.city_dir / "fetch").glob("*.png")) == ITEMS[:3]
    assert_consistent_ledger(full, done=3)

    viewpoints, fetch = Pipeline(recipe, fetch_stages(), tmp_path / "data").run(jobs=1, progress=False)
    assert (viewpoints.skipped, fetch.skipped, fetch.completed, fetch.failed) == (1, 3, 3, [])
    assert snapshot_files(full.city_dir) == uninterrupted_snapshots(tmp_path, server)


def test_a_full_disk_in_worker_processes_stops_the_run_as_well(
    tmp_path: Path, server: FlakyTileServer, recwarn: pytest.WarningsRecorder
) -> None:
    """Two loky workers: the item's ENOSPC crosses the process boundary, the jobs left are cancelled
    (without joblib's warning that they were), and no item is charged with a failure."""
    recipe = url_recipe(tmp_path, server.url_template)
    full = Pipeline(recipe, [ViewpointsStage(), FullDiskFetch(full_from="r0000c0002")], tmp_path / "data")
    with pytest.raises(DiskFullError, match=r"the run stopped at fetch r000\dc000\d; \d item\(s\) done"):
        full.run(jobs=2, progress=False)
    assert [str(w.message) for w in recwarn if w.category is UserWarning] == []
    done = {s.stage: s for s in full.status()}["fetch"].done
    assert done <= 2 and not (full.city_dir / "fetch" / "r0000c0002.png").exists()
    with sqlite3.connect(full.city_dir / "ledger.sqlite") as db:
        assert db.execute("SELECT count(*) FROM items WHERE status = 'failed'").fetchone() == (0,)

    _, fetch = Pipeline(recipe, fetch_stages(), tmp_path / "data").run(jobs=2, progress=False)
    assert (fetch.skipped, fetch.completed, fetch.failed) == (done, 6 - done, [])
    assert snapshot_files(full.city_dir) == uninterrupted_snapshots(tmp_path, server)


LEDGER_PAGES = 6
"""Pages of 512 bytes the ledger may hold: its schema, the viewpoints item and three fetch items."""


def test_a_full_ledger_stops_the_cli_with_one_line_and_a_rerun_finishes_identically(
    tmp_path: Path,
    server: FlakyTileServer,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """SQLite itself reports the ledger full (``max_page_count``), while it records a done item."""
    connect = sqlite3.connect

    def small_disk(*args: Any, **kwargs: Any) -> sqlite3.Connection:
        db = connect(*args, **kwargs)
        db.execute("PRAGMA page_size = 512")  # before the file exists: small pages fill with few items
        db.execute(f"PRAGMA max_page_count = {LEDGER_PAGES}")
        return db

    recipe = url_recipe(tmp_path, server.url_template)
    data = tmp_path / "data"
    argv = ["--data-dir", str(data), "run", str(recipe.path), "--stages", "viewpoints,fetch", "--jobs", "1"]
    monkeypatch.setattr(sqlite3, "connect", small_disk)
    assert cli.main([*argv, "--no-progress"]) == 2
    monkeypatch.undo()
    out, err = capsys.readouterr()
    city_dir = data / recipe.name
    assert out == "" and re.fullmatch(f"error: {message_pattern(city_dir, 'in stage fetch', 4)}\n", err)
    pipeline = Pipeline(recipe, fetch_stages(), data)
    assert_consistent_ledger(pipeline, done=3)  # the fourth snapshot is on disk, but not recorded: redone

    _, fetch = pipeline.run(jobs=1, progress=False)
    assert (fetch.skipped, fetch.completed, fetch.failed) == (3, 3, [])
    assert snapshot_files(city_dir) == uninterrupted_snapshots(tmp_path, server)
