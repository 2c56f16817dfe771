"""Saved models: what ``best.pt`` and ``final.pt`` hold, and a saved model as a policy for evaluation.

A saved model is the variant, K, γ and the weights: everything the greedy look-ahead policy needs, so γ
travels config → Algorithm 1 → file → evaluation and never back.
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass
from pathlib import Path

import torch

from hmp.errors import EvaluationError, TrainError
from hmp.learning.config import TrainConfig
from hmp.learning.device import cpu_weights, resolve_device
from hmp.learning.inference import network_value
from hmp.learning.model import ValueNetwork, network_from
from hmp.learning.policy import ValuePolicy
from hmp.sim.controllers import POLICIES, Baseline, PolicySource
from pipeline.jobs.atomic import write_bytes


@dataclass(frozen=True)
class SavedModel:
    """A trained network and the discount it was trained with."""

    net: ValueNetwork
    gamma: float


def save_model(path: Path, net: ValueNetwork, train: TrainConfig) -> None:
    """Write the run's variant and γ with the network's K and weights, atomically."""
    buffer = io.BytesIO()
    saved = {"variant": train.variant, "checkpoint_k": net.config.checkpoint_k, "gamma": train.gamma,
             "weights": cpu_weights(net)}  # fmt: skip
    torch.save(saved, buffer)
    write_bytes(path, buffer.getvalue())


def load_model(path: Path) -> SavedModel:
    """A model written by :func:`save_model` (files from before K was saved have K = 2)."""
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError) as exc:
        raise TrainError(f"{path}: not a model written by hmp train ({exc})") from exc
    net = network_from(saved["variant"], saved["weights"], saved.get("checkpoint_k", 2))
    return SavedModel(net, float(saved["gamma"]))


def load_greedy_policy(path: Path, device: str = "cpu") -> ValuePolicy:
    """A saved model's greedy policy (ε = 0), its values on ``device`` (cpu, cuda or auto)."""
    # One thread: episodes run in parallel processes, and a second OpenMP thread on a busy core makes a
    # 3 ms forward pass take ~100 ms.
    torch.set_num_threads(1)
    model = load_model(path)
    return ValuePolicy(network_value(model.net, resolve_device(device)), model.gamma)


@dataclass(frozen=True)
class TrainedPolicy:
    """A saved model as a :class:`~hmp.sim.controllers.PolicySource`: ``NAME=CHECKPOINT``."""

    name: str
    checkpoint: Path
    device: str = "cpu"
    """Where its values are computed; not part of its identity (the weights are)."""

    @property
    def identity(self) -> str:
        """The weights' sha256: the same file under another path is the same policy."""
        try:
            return hashlib.sha256(self.checkpoint.read_bytes()).hexdigest()
        except OSError as exc:
            raise EvaluationError(f"policy {self.name}: cannot read {self.checkpoint} ({exc})") from exc

    def make(self) -> ValuePolicy:
        return load_greedy_policy(self.checkpoint, self.device)


def policy_source(text: str, device: str = "cpu") -> PolicySource:
    """``orca`` or ``path`` (a baseline), or ``NAME=CHECKPOINT`` (a saved model, its values on ``device``),
    as the CLI takes them."""
    name, _, checkpoint = text.partition("=")
    if checkpoint:
        return TrainedPolicy(name, Path(checkpoint), device)
    if name not in POLICIES:
        raise EvaluationError(
            f"unknown policy {name!r}: give a baseline ({', '.join(POLICIES)}) or NAME=CHECKPOINT"
        )
    return Baseline(name)
