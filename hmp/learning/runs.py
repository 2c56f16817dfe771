"""The run folder: which config and dataset it belongs to, its CSV logs, and its resumable checkpoint.

``config.json`` (the config it ran with), ``dataset.json`` (the hashes of the manifests and of the splits
it trained on: other data or other splits are refused on resume), ``train.csv`` and ``validation.csv``,
``curves.png``, ``checkpoints/`` (``state.pt`` + ``replay-*.npz`` to resume, ``model-<phase>-<episodes>.pt``
per validation), ``best.pt`` and ``final.pt`` (what ``python -m hmp evaluate NAME=FILE`` takes),
``validation/`` (records).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from hmp.config_files import with_defaults
from hmp.errors import TrainError
from hmp.evaluation.metrics import TABLE_ROWS
from hmp.learning.choices import Choices
from hmp.learning.config import HmpConfig
from hmp.learning.replay import ReplayMemory
from hmp.learning.torch_files import load_plain
from pipeline.base.atomic import write_bytes, write_json
from pipeline.frozen.dataset import Dataset


def dataset_hash(dataset: Dataset) -> str:
    """One hash of the dataset's manifests (which hold every shard's sha256)."""
    manifests = sorted(json.dumps(m, sort_keys=True) for m in dataset.manifests)
    return hashlib.sha256("\n".join(manifests).encode()).hexdigest()


RESUMABLE_CHANGES = ("rl_episodes", "workers", "envs_per_worker", "device")
"""Settings a resumed run may change: a longer run, another machine."""
V_LEARNING_SETTINGS = (
    "rl_lr",
    "rl_rank_weight",
    "rl_rank_states",
    "collect_while_learning",
    "rl_return_steps",
    "rl_targets",
    "rl_dagger_interval",
    "rl_dagger_episodes",
    "exploration",
    "epsilon_start",
    "epsilon_end",
    "epsilon_decay_episodes",
    "episodes_per_round",
    "train_batches",
    "target_update_episodes",
    "validation_interval",
    "checkpoint_interval",
)
"""Settings that only shape V-learning: a run may change them until its first V-learning round, so that
one imitation (the longer part of a small run) can be continued by several V-learning protocols (a copy
of the run folder each)."""


SAME_DATA = ("manifest_sha256", "splits_sha256")
"""The fields of a :func:`dataset_record` that a run's data must keep: the shards and the splits."""


def dataset_record(dataset: Dataset) -> dict[str, Any]:
    """What ``dataset.json`` holds: :func:`dataset_hash`, the splits' hash and the shard folders."""
    return {
        "manifest_sha256": dataset_hash(dataset),
        "splits_sha256": dataset.splits_hash,
        "shards": [str(d) for d in dataset.shard_dirs],
    }


def claim_run(out: Path, config: HmpConfig, dataset: Dataset, v_learning_started: bool) -> None:
    """Record the config and dataset of a new run, or check that a resumed run has the same ones (up to
    :data:`RESUMABLE_CHANGES`, and :data:`V_LEARNING_SETTINGS` while its V-learning has not started)."""
    settings = config.as_json()
    digest = dataset_record(dataset)
    config_file, dataset_file = out / "config.json", out / "dataset.json"
    if config_file.exists():
        held = with_defaults(json.loads(config_file.read_text()), HmpConfig().as_json())
        changeable = RESUMABLE_CHANGES if v_learning_started else RESUMABLE_CHANGES + V_LEARNING_SETTINGS
        free = {k: settings["train"][k] for k in changeable}
        if {**held, "train": {**held["train"], **free}} != settings:
            raise TrainError(
                f"{out} is a run of another config; train it with {config_file} or use a new --out"
            )
    if dataset_file.exists():
        check_same_data(json.loads(dataset_file.read_text()), digest, dataset_file, dataset)
    write_json(config_file, settings)  # rl_episodes may have grown: the run goes on
    if not dataset_file.exists():
        write_json(dataset_file, digest)


def check_same_data(held: dict[str, Any], digest: dict[str, Any], record: Path, dataset: Dataset) -> None:
    """Refuse to go on with a run (recorded in ``record``) on other data or other splits than it began
    with; a record from before runs kept their splits' hash is refused too, saying how to add it."""
    if held.get("manifest_sha256") != digest["manifest_sha256"]:
        raise TrainError(
            f"{record.parent} was trained on another dataset (manifest hash in {record}); refusing"
        )
    if "splits_sha256" not in held:
        raise TrainError(
            f"{record} holds no splits hash (recorded before runs kept one), so the run's splits cannot be "
            f"checked against {dataset.splits_path}: use a new --out, or if it was trained on these splits, "
            f'add "splits_sha256": {json.dumps(digest["splits_sha256"])} to {record}'
        )
    if held["splits_sha256"] != digest["splits_sha256"]:
        raise TrainError(
            f"{record.parent} was trained on other splits (sha256 {held['splits_sha256']} in {record}, "
            f"{digest['splits_sha256']} for {dataset.splits_path}); resume it with its own splits table "
            "or use a new --out"
        )


def model_file(out: Path, phase: str, episodes: int) -> Path:
    """The weights validated at ``phase`` (init, il, rl) after ``episodes`` of V-learning."""
    return out / "checkpoints" / f"model-{phase}-{episodes:07d}.pt"


LOG_FIELDS = ("phase", "episodes", "epsilon", "loss", "rank_loss", "SR", "CR", "timeout", "reward", "seconds")
"""train.csv's columns: ``loss`` is the values' (MSE), ``rank_loss`` the ranking loss's (NaN without it)."""
VALIDATION_FIELDS = ("phase", "episodes", "val_episodes", *TABLE_ROWS)


def write_csv(path: Path, fields: Sequence[str], rows: Sequence[dict[str, Any]]) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(fields), extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_bytes(path, buffer.getvalue().encode())


def save_checkpoint(
    folder: Path, state: dict[str, Any], memory: ReplayMemory | None, tag: str, choices: Choices | None = None
) -> None:
    """The replay memory and the stored choices first, then the state naming them: a kill in between
    leaves the previous set."""
    names: dict[str, str | None] = {"replay": None, "choices": None}
    for key, arrays in (("replay", memory), ("choices", choices)):
        if arrays is not None:
            name = names[key] = f"{key}-{tag}.npz"
            arrays.save(folder / name)
    buffer = io.BytesIO()
    torch.save({**state, **names}, buffer)
    write_bytes(folder / "state.pt", buffer.getvalue())
    for key, kept in names.items():
        for old in folder.glob(f"{key}-*.npz"):
            if old.name != kept:
                old.unlink(missing_ok=True)


STATE_KEYS = frozenset({"phase", "il_epochs_done", "episodes", "best_ws", "net", "target", "optimiser",
                        "rng", "log", "validations", "replay"})  # fmt: skip
"""What every ``state.pt`` holds (``dagger_done`` and ``choices`` are newer, so optional)."""


def load_checkpoint(folder: Path) -> tuple[dict[str, Any], ReplayMemory | None, Choices | None] | None:
    """The last :func:`save_checkpoint`'s state, replay memory and choices, or None if there is none."""
    path = folder / "state.pt"
    if not path.exists():
        return None
    state = load_plain(path, "a checkpoint written by hmp train", TrainError)
    if not state.keys() >= STATE_KEYS:
        missing = ", ".join(sorted(STATE_KEYS - state.keys()))
        raise TrainError(f"{path}: not a checkpoint written by hmp train (no {missing})")
    replay, choices = state.pop("replay"), state.pop("choices", None)
    for name in (n for n in (replay, choices) if n is not None):
        if not isinstance(name, str) or Path(name).name != name:
            raise TrainError(f"{path}: names {name!r} as its arrays' file, not a file beside it; refusing")
    return (
        state,
        None if replay is None else ReplayMemory.load(folder / replay),
        None if choices is None else Choices.load(folder / choices),
    )
