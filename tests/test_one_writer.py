"""One writer per folder: ``hmp train``, ``hmp evaluate`` and ``pipeline splits`` refuse a folder that
another process is writing, in one line naming the holder, before they write anything; on the small real
Kluuvi dataset. The holder here is this test process, through the same lock every command takes."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from hmp.__main__ import main as hmp_main
from hmp.data import DataSpec
from pipeline.base.atomic import LOCK_FILE, exclusive
from pipeline.cli import main as pipeline_main
from pipeline.frozen.dataset import Dataset


@pytest.fixture(scope="module")
def data(kluuvi_dataset: Dataset) -> DataSpec:
    return DataSpec(kluuvi_dataset.shard_dirs, kluuvi_dataset.splits_path)


def files(folder: Path) -> dict[str, bytes]:
    return {str(f.relative_to(folder)): f.read_bytes() for f in sorted(folder.rglob("*"))
            if f.is_file() and f.name != LOCK_FILE}  # fmt: skip


def refused(err: str, folder: Path) -> bool:
    """The last line of stderr is the refusal, naming this process as the holder."""
    holder = f"someone else (pid {os.getpid()})"
    return err.strip().splitlines()[-1] == f"error: another {holder} is already working on {folder}; refused"


def test_a_second_evaluation_of_one_folder_is_refused_and_writes_nothing(
    data: DataSpec, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "eval"
    args = ["evaluate", "--data", *map(str, data.shards), "--episodes", "2", "--agents", "3", "--jobs", "1",
            "--policies", "orca", "--out", str(out)]  # fmt: skip
    assert hmp_main(args) == 0
    before = files(out)
    capsys.readouterr()
    with exclusive(out, "someone else"):
        assert hmp_main([*args[:-1], str(out)]) == 2
    assert refused(capsys.readouterr().err, out) and files(out) == before
    assert hmp_main(args) == 0  # the lock went with its holder


def test_a_second_training_of_one_run_is_refused_before_it_claims_the_folder(
    data: DataSpec, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    with exclusive(out, "someone else"):
        args = ["train", "--config", "smoke", "--data", *map(str, data.shards), "--splits", str(data.splits),
                "--out", str(out), "--jobs", "1"]  # fmt: skip
        assert hmp_main(args) == 2
    assert refused(capsys.readouterr().err, out) and files(out) == {}


def test_a_splits_redraw_waits_for_no_run_it_is_refused_while_one_holds_the_city(
    kluuvi_dataset: Dataset, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    source = kluuvi_dataset.shard_dirs[0].parent  # data/kluuvi, beside its recipe
    city = tmp_path / "data" / "kluuvi"
    shutil.copytree(source, city, ignore=shutil.ignore_patterns(LOCK_FILE))
    recipe = shutil.copy(source.parent.parent / "kluuvi.toml", tmp_path / "kluuvi.toml")
    table = city / "splits" / "splits.parquet"
    before = table.read_bytes()
    args = ["--data-dir", str(tmp_path / "data"), "splits", str(recipe), "--seed", "7"]
    with exclusive(city, "someone else"):  # as `pipeline run kluuvi` holds it
        assert pipeline_main(args) == 2
    assert refused(capsys.readouterr().err, city) and table.read_bytes() == before
    assert pipeline_main(args) == 0 and table.read_bytes() != before
