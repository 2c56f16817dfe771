"""A full disk in ``hmp train`` and ``hmp evaluate`` ends in the pipeline's one line (rc 2), what was done
is kept, and a rerun with space finishes as an uninterrupted run would, on the small real Kluuvi dataset.
The disk fills by injection: every atomic rename after the ``n``-th fails with ENOSPC, as on a full disk."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest

from hmp.__main__ import main
from hmp.data import DataSpec
from hmp.evaluation.evaluate import load_results
from pipeline.frozen.dataset import Dataset


@pytest.fixture(scope="module")
def data(kluuvi_dataset: Dataset) -> DataSpec:
    return DataSpec(kluuvi_dataset.shard_dirs, kluuvi_dataset.splits_path)


def fill_disk_after(monkeypatch: pytest.MonkeyPatch, renames: int, inside: Path) -> None:
    """Atomic writes under ``inside`` succeed ``renames`` times, then every one fails with ENOSPC."""
    replace, done = os.replace, [0]

    def full(src: str | Path, dst: str | Path) -> None:
        if Path(dst).is_relative_to(inside):
            if done[0] >= renames:
                raise OSError(errno.ENOSPC, "No space left on device", str(src))
            done[0] += 1
        replace(src, dst)

    monkeypatch.setattr(os, "replace", full)


def one_line(err: str, out: Path, stopped: str) -> None:
    """The error is one line, the last on stderr (progress bars come before it), without a traceback."""
    assert "Traceback" not in err and err.count("error: ") == 1
    line = err.strip().splitlines()[-1]
    assert line.startswith(f"error: no space left on device for {out} (") and f"free): {stopped}" in line


def test_a_full_disk_in_training_is_one_line_and_the_run_resumes(
    data: DataSpec, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["train", "--config", "smoke", "--data", *map(str, data.shards), "--splits", str(data.splits),
            "--jobs", "1"]  # fmt: skip
    whole, full = tmp_path / "whole", tmp_path / "full"
    assert main([*args, "--out", str(whole)]) == 0
    with monkeypatch.context() as patch:
        fill_disk_after(patch, 12, full)
        assert main([*args, "--out", str(full)]) == 2
    one_line(capsys.readouterr().err, full, "the training stopped; its last checkpoint is kept")
    assert not list(full.rglob("*.partial"))
    assert main([*args, "--out", str(full)]) == 0
    assert (full / "final.pt").read_bytes() != b"" and (full / "validation.csv").read_text() == (
        whole / "validation.csv"
    ).read_text()


def test_a_full_disk_in_evaluation_is_one_line_keeping_the_records_written(
    data: DataSpec, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["evaluate", "--data", *map(str, data.shards), "--episodes", "6", "--agents", "3", "--jobs", "1",
            "--policies", "orca", "path"]  # fmt: skip
    whole, full = tmp_path / "whole", tmp_path / "full"
    assert main([*args, "--out", str(whole)]) == 0
    with monkeypatch.context() as patch:
        fill_disk_after(patch, 2, full)  # evaluation.json and policies.json, then the first chunk meets it
        assert main([*args, "--out", str(full)]) == 2
    one_line(capsys.readouterr().err, full, "the evaluation stopped; the records written are kept")
    assert not list(full.rglob("*.partial"))
    assert main([*args, "--out", str(full)]) == 0
    assert load_results(full, ["orca", "path"]) == load_results(whole, ["orca", "path"])
