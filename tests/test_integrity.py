"""A dataset on disk is checked on open: the shards' manifest (every field's type, the counts against the
files' rows, every file inside the folder) and the splits table against its own manifest (``splits.json``:
the shards it was drawn from, the counts, the labels' hash, the file's sha256); and runs, evaluations and
shipped networks refuse to go on over other splits. Each case is the real Kluuvi dataset copied and
tampered with as a user or a damaged disk would. Before these checks, each opened silently (all-train,
unknown labels, no splits manifest, other shards, wrong counts or rows, a shard outside the folder) or
failed with a raw ``KeyError``, ``AttributeError``, ``OSError`` or ``ArrowInvalid`` traceback."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shlex
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from hmp.__main__ import main as hmp_main
from hmp.data import DataSpec
from hmp.errors import EvaluationError, TrainError
from hmp.evaluation.evaluate import evaluate
from hmp.learning.config import load_config
from hmp.learning.model import network_from
from hmp.learning.runs import claim_run, dataset_record
from hmp.learning.saved import save_model
from hmp.learning.train import train
from hmp.reproduce import Network, shipped
from hmp.sim.config import with_agents_per_spawn
from hmp.sim.controllers import Baseline
from pipeline.base.backends import Backend
from pipeline.base.errors import DatasetError
from pipeline.cli import main as pipeline_main
from pipeline.frozen.dataset import EPISODES_SCHEMA, Dataset
from pipeline.frozen.manifests import MANIFEST, splits_hash
from pipeline.recipe.settings import SplitSettings
from pipeline.stages.shards import write_shard
from pipeline.stages.splits import make_splits
from tests.conftest import kluuvi_recipe

SMOKE = load_config("smoke")
SERIAL = Backend(jobs=1)


@dataclass(frozen=True)
class Copy:
    """A copy of the Kluuvi dataset laid out as ``data/kluuvi/{shards,splits}``, to tamper with."""

    shards: Path
    splits: Path

    def open(self, splits: Path | None = None) -> Dataset:
        return Dataset([self.shards], splits=splits or self.splits)

    @property
    def data(self) -> DataSpec:
        return DataSpec((self.shards,), self.splits)

    def manifest(self) -> dict[str, Any]:
        return json.loads((self.shards / MANIFEST).read_text())

    def write_manifest(self, manifest: Any) -> None:
        (self.shards / MANIFEST).write_text(json.dumps(manifest))

    def episodes_shard(self) -> dict[str, Any]:
        return next(s for s in self.manifest()["shards"] if s["table"] == "episodes")

    def relabel(self, labels: list[str]) -> None:
        """Rewrite the table's labels with pyarrow, as a user editing it would (its manifest untouched)."""
        table = pq.read_table(self.splits)
        pq.write_table(table.set_column(2, "split", pa.array(labels)), self.splits)

    def labels(self) -> list[str]:
        return pq.read_table(self.splits)["split"].to_pylist()


@pytest.fixture
def copy(kluuvi_dataset: Dataset, tmp_path: Path) -> Copy:
    city = tmp_path / "data" / "kluuvi"
    shutil.copytree(kluuvi_dataset.shard_dirs[0], city / "shards")
    assert kluuvi_dataset.splits_path is not None
    shutil.copytree(kluuvi_dataset.splits_path.parent, city / "splits")
    return Copy(city / "shards", city / "splits" / "splits.parquet")


def refusal(copy: Copy, match: str, splits: Path | None = None) -> str:
    """The one-line message with which opening ``copy`` is refused."""
    with pytest.raises(DatasetError, match=match) as refused:
        copy.open(splits)
    message = str(refused.value)
    assert "\n" not in message
    return message


def test_an_untouched_copy_opens_with_the_hash_of_its_labels(copy: Copy, kluuvi_dataset: Dataset) -> None:
    """The baseline of every case below: the copy as drawn opens, and its hash is its labels'."""
    dataset = copy.open()
    assert dataset.splits_hash == splits_hash(dataset.split_of) == kluuvi_dataset.splits_hash
    assert {"train", "val", "test"} <= set(dataset.split_of.values())
    assert Dataset([copy.shards]).splits_hash is None


# -- the splits table --------------------------------------------------------------------------------


def test_splits_relabelled_all_train_are_refused(copy: Copy) -> None:
    """Before: opened, every test episode in training."""
    labels = copy.labels()
    copy.relabel(["train"] * len(labels))
    message = refusal(
        copy, r"splits\.parquet: train \d+, val 0, test 0, unseen 0, reserved 0 episodes, splits\.json says"
    )
    assert f"{copy.splits}:" in message and "redraw it: python -m pipeline" in message


def test_splits_with_labels_swapped_keeping_the_counts_are_refused_by_their_hash(copy: Copy) -> None:
    swap = {"train": "test", "test": "train"}
    labels = copy.labels()
    assert labels.count("train") == labels.count("test")  # so only the hash can tell
    copy.relabel([swap.get(label, label) for label in labels])
    refusal(copy, "its labels are not those splits.json hashed; the table was changed after it was drawn")


def test_unknown_labels_are_refused(copy: Copy) -> None:
    """Before: opened with 0 train episodes, and ``hmp train`` said the train split was empty."""
    copy.relabel(["holdout"] * len(copy.labels()))
    refusal(copy, r"labels holdout are no split \(splits are train, val, test, unseen, reserved\)")


@pytest.mark.parametrize("at", [0.005, 0.03, 0.17, 0.5, 0.9])
def test_a_flipped_byte_in_the_splits_table_is_refused_naming_the_file(copy: Copy, at: float) -> None:
    """Before: OSError, ArrowInvalid or UnicodeDecodeError tracebacks, or (in a statistic) silence."""
    data = bytearray(copy.splits.read_bytes())
    data[int(at * len(data))] ^= 0xFF
    copy.splits.write_bytes(bytes(data))
    message = refusal(copy, "splits.parquet: ")
    assert message.startswith(f"{copy.splits}: ") and "redraw it: python -m pipeline" in message


def test_a_truncated_splits_table_is_refused(copy: Copy) -> None:
    """Before: ArrowInvalid "Parquet magic bytes not found in footer"."""
    copy.splits.write_bytes(copy.splits.read_bytes()[:-100])
    refusal(copy, r"splits\.parquet: not a readable splits table \(.*magic bytes")


def test_splits_without_a_manifest_are_refused_with_the_command_that_draws_the_same_ones(
    copy: Copy, tmp_path: Path
) -> None:
    """Tables drawn before splits had manifests: the message's command redraws them (drawing is
    deterministic), through the same code as the city's stage: the same table and manifest, byte for byte."""
    before = copy.open()
    manifest = copy.splits.with_suffix(".json")
    drawn = {p.name: p.read_bytes() for p in (copy.splits, manifest)}
    manifest.unlink()
    message = refusal(copy, "splits.parquet: no manifest splits.json beside it")
    command = message.split("which gives the same labels: ")[1]
    data_dir = copy.shards.parent.parent
    assert command == (
        f"python -m pipeline --data-dir {data_dir} splits kluuvi --seed 0 --test 0.25 --val 0.25 "
        f"--train 0.5 --by map --out {copy.splits.parent}"
    )
    recipe = kluuvi_recipe(tmp_path)  # the recipe the city was built with: its name is kluuvi
    argv = [str(recipe) if word == "kluuvi" else word for word in shlex.split(command)[3:]]
    assert pipeline_main(argv) == 0
    after = copy.open()
    assert after.split_of == before.split_of and after.splits_hash == before.splits_hash
    assert {p.name: p.read_bytes() for p in (copy.splits, manifest)} == drawn


def test_splits_drawn_from_other_shards_are_refused_naming_them(copy: Copy) -> None:
    """The shards frozen again without their last episode (manifest, sha256 and counts all consistent),
    opened with the splits of the shards before."""
    manifest = copy.manifest()
    entry = next(s for s in manifest["shards"] if s["table"] == "episodes")
    rows = pq.read_table(copy.shards / entry["file"]).to_pylist()[:-1]
    entry.update(write_shard(copy.shards / entry["file"], rows, EPISODES_SCHEMA, 64))
    manifest["counts"]["episodes"] -= 1
    copy.write_manifest(manifest)
    assert len(Dataset([copy.shards])) == len(rows)  # valid shards, just other ones
    message = refusal(
        copy, "splits.parquet: drawn from other shards .* than those opened: drawn from kluuvi "
    )
    assert (
        f"opened {copy.shards} (kluuvi) " in message and "redraw it over these: python -m pipeline" in message
    )


def test_the_splits_manifest_itself_is_checked(copy: Copy) -> None:
    path = copy.splits.with_suffix(".json")
    manifest = json.loads(path.read_text())
    for broken, match in (
        ("[]", "splits.json: is a JSON list, expected an object"),
        ("{", "splits.json: not a readable splits manifest"),
        (
            json.dumps({**manifest, "counts": [1, 2]}),
            r"splits\.json: \[counts\] is a list, expected an object",
        ),
        (
            json.dumps({k: v for k, v in manifest.items() if k != "shards"}),
            r"splits\.json: \[shards\] missing",
        ),
        (json.dumps({**manifest, "schema_version": 9}), "splits.json: schema version 9, expected 1"),
    ):
        path.write_text(broken)
        refusal(copy, match)


# -- the shards' manifest ----------------------------------------------------------------------------


def test_a_manifest_that_is_a_json_list_is_refused(copy: Copy) -> None:
    """Before: AttributeError: 'list' object has no attribute 'get'."""
    copy.write_manifest([copy.manifest()])
    refusal(copy, "manifest.json: is a JSON list, expected an object; rebuild the shards")


def test_a_manifest_without_shards_is_refused(copy: Copy) -> None:
    """Before: KeyError: 'shards'."""
    copy.write_manifest({k: v for k, v in copy.manifest().items() if k != "shards"})
    refusal(copy, r"manifest\.json: \[shards\] missing; rebuild the shards: python -m pipeline run kluuvi")


@pytest.mark.parametrize(
    ("tamper", "match"),
    [
        (lambda m: m.update(counts=[1, 2]), r"\[counts\] is a list, expected an object"),
        (lambda m: m.update(shards={}), r"\[shards\] is a object, expected a list"),
        (lambda m: m["shards"][0].update(rows="9"), r"\[shards\[0\]\.rows\] '9' has type str; expected int"),
        (lambda m: m["shards"][0].update(rows=True), r"\[shards\[0\]\.rows\] True has type bool"),
        (lambda m: m["shards"][0].update(file=7), r"\[shards\[0\]\.file\] 7 has type int; expected str"),
        (lambda m: m["shards"][0].update(table="paths"), r"\[shards\[0\]\.table\] 'paths'; expected maps or"),
        (
            lambda m: m["shards"].append(m["shards"][0]),
            r"\[shards\[2\]\.file\] 'maps-00000.parquet' is listed",
        ),
        (lambda m: m["shards"].__setitem__(0, "maps-00000.parquet"), r"\[shards\[0\]\] is a JSON string"),
    ],
)
def test_every_field_of_the_manifest_that_is_read_has_its_type(copy: Copy, tamper: Any, match: str) -> None:
    manifest = copy.manifest()
    tamper(manifest)
    copy.write_manifest(manifest)
    refusal(copy, f"manifest.json: {match}")


def test_manifest_counts_that_are_not_the_shards_rows_are_refused(copy: Copy) -> None:
    """Before: opened, the card and the export reporting counts the shards do not hold."""
    manifest = copy.manifest()
    manifest["counts"]["episodes"] += 1
    copy.write_manifest(manifest)
    refusal(copy, r"manifest\.json: \[counts\.episodes\] \d+, but its shards hold \d+ rows")


def test_a_shard_whose_rows_are_not_the_manifests_is_refused(copy: Copy) -> None:
    """The Parquet metadata's row count against the manifest's (its counts kept consistent with it)."""
    manifest = copy.manifest()
    entry = next(s for s in manifest["shards"] if s["table"] == "episodes")
    entry["rows"] += 1
    manifest["counts"]["episodes"] += 1
    copy.write_manifest(manifest)
    refusal(copy, rf"{entry['file']}: {entry['rows'] - 1} rows, the manifest says {entry['rows']}")


@pytest.mark.parametrize("how", ["parent", "absolute", "link"])
def test_a_shard_outside_the_folder_is_refused(copy: Copy, how: str) -> None:
    """Before: read from wherever the manifest pointed."""
    manifest = copy.manifest()
    entry = next(s for s in manifest["shards"] if s["table"] == "episodes")
    outside = copy.shards.parent / "outside.parquet"
    shutil.move(copy.shards / entry["file"], outside)
    if how == "link":
        (copy.shards / entry["file"]).symlink_to(outside)
    else:
        entry["file"] = "../outside.parquet" if how == "parent" else str(outside)
    copy.write_manifest(manifest)
    found = {
        "parent": r"'\.\./outside\.parquet' is not a file name inside",
        "absolute": f"'{outside}' is not a file name inside",
        "link": f"'{entry['file']}' resolves to {outside}, outside {copy.shards}",
    }
    refusal(copy, r"manifest\.json: \[shards\[1\]\.file\] " + found[how])


# -- hmp: train, evaluate, reproduce ---------------------------------------------------------------


def test_hmp_train_refusing_a_bad_dataset_says_why_in_a_line_and_leaves_no_out_folder(
    copy: Copy, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before: an ArrowInvalid traceback, and an empty --out folder left behind."""
    copy.splits.write_bytes(copy.splits.read_bytes()[:-100])
    out = tmp_path / "run"
    argv = ["train", "--config", "smoke", "--data", str(copy.shards), "--splits", str(copy.splits)]
    assert hmp_main([*argv, "--out", str(out), "--jobs", "1"]) == 2
    error = capsys.readouterr().err
    assert error.startswith(f"error: {copy.splits}: not a readable splits table") and error.count("\n") == 1
    assert not out.exists()


def other_splits(copy: Copy) -> Path:
    """Splits over the same shards drawn with another seed: a real, valid table, other labels."""
    table = copy.shards.parent / "other-splits" / "splits.parquet"
    make_splits([copy.shards], SplitSettings(train=0.5, val=0.25, test=0.25, seed=1), table)
    assert copy.open(table).splits_hash != copy.open().splits_hash
    return table


def test_a_run_resumed_with_other_splits_is_refused(copy: Copy, tmp_path: Path) -> None:
    out = tmp_path / "run"
    claim_run(out, SMOKE, copy.open(), v_learning_started=False)  # as a run begun on the copy's splits
    recorded = (out / "dataset.json").read_text()
    assert json.loads(recorded)["splits_sha256"] == copy.open().splits_hash
    with pytest.raises(
        TrainError, match=f"{out} was trained on other splits .* resume it with its own splits"
    ):
        train(DataSpec((copy.shards,), other_splits(copy)), SMOKE, out, SERIAL, progress=False)
    assert (out / "dataset.json").read_text() == recorded


def test_a_run_recorded_without_a_splits_hash_is_refused_saying_how_to_add_it(
    copy: Copy, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    dataset = copy.open()
    claim_run(out, SMOKE, dataset, v_learning_started=False)
    record = json.loads((out / "dataset.json").read_text())
    del record["splits_sha256"]  # as runs recorded before they kept one
    (out / "dataset.json").write_text(json.dumps(record))
    with pytest.raises(
        TrainError, match=f'holds no splits hash .* add "splits_sha256": "{dataset.splits_hash}"'
    ):
        claim_run(out, SMOKE, dataset, v_learning_started=False)
    (out / "dataset.json").write_text(json.dumps({**record, "splits_sha256": dataset.splits_hash}))
    claim_run(out, SMOKE, dataset, v_learning_started=False)  # as the message says: then it goes on


def test_an_evaluation_resumed_with_other_splits_is_refused(copy: Copy, tmp_path: Path) -> None:
    """Over all episodes (split None), so that the episodes are the same and only the splits differ."""
    three = with_agents_per_spawn(SMOKE, 3)
    out = tmp_path / "evaluation"
    evaluate(
        copy.data, [Baseline("path")], out, three, split=None, episodes=1, backend=SERIAL, progress=False
    )
    other = DataSpec((copy.shards,), other_splits(copy))
    with pytest.raises(EvaluationError, match=r"holds an evaluation with other settings \(splits_sha256\)"):
        evaluate(
            other, [Baseline("path")], out, three, split=None, episodes=1, backend=SERIAL, progress=False
        )
    recorded = json.loads((out / "evaluation.json").read_text())
    assert recorded["splits_sha256"] == copy.open().splits_hash
    del recorded["splits_sha256"]  # as evaluations recorded before they kept one
    (out / "evaluation.json").write_text(json.dumps(recorded))
    with pytest.raises(EvaluationError, match=r'holds no splits hash .* add "splits_sha256"'):
        evaluate(
            copy.data, [Baseline("path")], out, three, split=None, episodes=1, backend=SERIAL, progress=False
        )


def test_a_shipped_network_is_taken_up_only_with_its_splits(copy: Copy, tmp_path: Path) -> None:
    """``make reproduce`` trains again a network shipped for other splits, or without their hash."""
    models = tmp_path / "models"
    net = Network("sarl", dataclasses.replace(SMOKE, train=dataclasses.replace(SMOKE.train, variant="sarl")),
                  tmp_path / "run")  # fmt: skip
    models.mkdir()
    save_model(models / "sarl.pt", network_from("sarl"), net.config)  # as shipped before files kept data
    weights = (models / "sarl.pt").read_bytes()
    record = dataset_record(copy.open())

    def ship(dataset: dict[str, Any]) -> None:
        about = {
            "config": net.config.as_json(),
            "dataset": dataset,
            "sha256": hashlib.sha256(weights).hexdigest(),
        }
        (models / "sarl.json").write_text(json.dumps(about))

    ship(record)
    assert shipped(net, models, record) is not None
    assert shipped(net, models, dataset_record(copy.open(other_splits(copy)))) is None
    ship({k: v for k, v in record.items() if k != "splits_sha256"})
    assert shipped(net, models, record) is None
