"""What a user names and what hmp reads from disk are data, never paths outside their folder or code: a
policy name cannot delete a folder, and a crafted run state or model file runs nothing, each refused in one
line (rc 2) before any work, on the small real Kluuvi dataset."""

from __future__ import annotations

import io
from pathlib import Path

import pytest
import torch

from hmp.__main__ import main
from hmp.data import DataSpec
from hmp.errors import TrainError
from hmp.learning.config import HmpConfig, TrainConfig
from hmp.learning.model import network_from
from hmp.learning.saved import load_model, save_model
from pipeline.frozen.dataset import Dataset


@pytest.fixture(scope="module")
def data(kluuvi_dataset: Dataset) -> DataSpec:
    return DataSpec(kluuvi_dataset.shard_dirs, kluuvi_dataset.splits_path)


class Marker:
    """Unpickled, it creates a file: what a hostile ``.pt`` would do, harmlessly."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):  # type: ignore[no-untyped-def]
        return open, (str(self.path), "w")


def crafted(path: Path, marker: Path, **plain: object) -> Path:
    """A ``.pt`` holding plain values and one object whose unpickling creates ``marker``."""
    buffer = io.BytesIO()
    torch.save({**plain, "payload": Marker(marker)}, buffer)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(buffer.getvalue())
    return path


def tree(folder: Path) -> dict[str, bytes]:
    return {str(f.relative_to(folder)): f.read_bytes() for f in sorted(folder.rglob("*")) if f.is_file()}


def evaluate_args(data: DataSpec, out: Path, *policies: str) -> list[str]:
    return ["evaluate", "--data", *map(str, data.shards), "--episodes", "2", "--agents", "3", "--jobs", "1",
            "--policies", *policies, "--out", str(out)]  # fmt: skip


@pytest.mark.parametrize("name", ["..", "../..", "", "a/b", ".hidden", "x" * 65, "_a", "white space"])
def test_a_policy_name_that_is_not_a_plain_name_is_refused_and_removes_nothing(
    data: DataSpec, tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    out = tmp_path / "parent" / "out"
    assert main(evaluate_args(data, out, "orca")) == 0
    (tmp_path / "parent" / "keep.parquet").write_bytes(b"the parent's file")
    weights = tmp_path / "final.pt"
    save_model(weights, network_from("sarl"), HmpConfig(train=TrainConfig(variant="sarl")))
    before, parent = tree(out), tree(tmp_path / "parent")
    capsys.readouterr()
    assert main(evaluate_args(data, out, "orca", f"{name}={weights}")) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: policy name {name!r}: use 1-64 letters, digits") and "\n" not in err
    assert tree(out) == before and tree(tmp_path / "parent") == parent


def test_a_crafted_run_state_runs_nothing_and_is_refused_in_one_line(
    data: DataSpec, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, marker = tmp_path / "run", tmp_path / "ran"
    crafted(out / "checkpoints" / "state.pt", marker, phase="il", episodes=0)
    args = ["train", "--config", "smoke", "--data", *map(str, data.shards), "--splits", str(data.splits),
            "--out", str(out), "--jobs", "1"]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "state.pt: not a checkpoint written by hmp train" in err and "could run code" in err
    assert "\n" not in err and not marker.exists()
    assert not (out / "config.json").exists()  # refused before the run was claimed


def test_a_crafted_model_runs_nothing_and_is_refused_before_any_episode(
    data: DataSpec, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    marker, out = tmp_path / "ran", tmp_path / "out"
    model = crafted(tmp_path / "evil.pt", marker, variant="sarl", gamma=0.9, weights={})
    assert main(evaluate_args(data, out, "orca", f"evil={model}")) == 2
    err = capsys.readouterr().err.strip()
    assert "evil.pt: not a model written by hmp train" in err and "could run code" in err
    assert "\n" not in err and not marker.exists()
    assert not out.exists()  # nothing run, nothing written: not even the orca robot's records


def genuine_model(path: Path) -> Path:
    save_model(path, network_from("hmp-drl"), HmpConfig())
    return path


BAD_MODELS = {
    "empty": lambda p: p.write_bytes(b""),
    "not torch": lambda p: p.write_text("a text file, not a model\n"),
    "truncated": lambda p: p.write_bytes(genuine_model(p).read_bytes()[:2000]),
    "a tensor": lambda p: torch.save(torch.zeros(3), p),
    "no variant": lambda p: torch.save({"weights": {}, "gamma": 0.9}, p),
    "unknown variant": lambda p: torch.save({"variant": "dqn", "weights": {}, "gamma": 0.9}, p),
    "other architecture": lambda p: torch.save(
        {"variant": "hmp-drl", "gamma": 0.9, "weights": network_from("sarl").state_dict()}, p
    ),
}


@pytest.mark.parametrize("kind", sorted(BAD_MODELS))
def test_a_file_that_is_not_a_model_is_one_line_naming_it(tmp_path: Path, kind: str) -> None:
    path = tmp_path / "model.pt"
    BAD_MODELS[kind](path)
    with pytest.raises(TrainError, match=r"model\.pt: (not a model written by hmp train|its weights)") as err:
        load_model(path)
    assert "\n" not in str(err.value)
