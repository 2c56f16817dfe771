"""Saved models: what ``best.pt`` and ``final.pt`` hold, and a saved model as a policy for evaluation.

A saved model is the variant, K, γ with the time step and preferred speed it discounts over, how it was shown
its checkpoints, the reward its look-ahead scores steps with and the weights: everything the greedy
look-ahead policy needs, so the discount, the checkpoint view and the reward travel config → Algorithm 1 →
file → evaluation and never back.
"""

from __future__ import annotations

import hashlib
import io
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch

from hmp.config_files import with_defaults
from hmp.errors import EvaluationError, TrainError
from hmp.evaluation.evaluate import check_policy_name
from hmp.learning.config import VARIANTS, HmpConfig
from hmp.learning.device import cpu_weights, resolve_device
from hmp.learning.inference import network_value
from hmp.learning.model import ValueNetwork, network_from
from hmp.learning.policy import ValuePolicy
from hmp.learning.threads import start_episode_worker
from hmp.learning.torch_files import load_plain
from hmp.sim.checkpoints import VIEW, CheckpointConfig
from hmp.sim.config import Discount, SimConfig
from hmp.sim.controllers import POLICIES, Baseline, PolicySource
from hmp.sim.reward import SCORING, RewardConfig
from pipeline.base.atomic import write_bytes

SHIPPED = Path(__file__).resolve().parents[2] / "reports" / "models"
"""Where the shipped networks are: ``reports/models/<name>.pt`` beside its JSON."""


@dataclass(frozen=True)
class SavedModel:
    """A trained network, the discount and reward it was trained with and how it was shown its checkpoints."""

    net: ValueNetwork
    discount: Discount
    """γ with the time step and preferred speed it was trained over: the network runs under no other."""
    checkpoint_view: dict[str, Any]
    """The run's ``[checkpoints]`` settings of :data:`~hmp.sim.checkpoints.VIEW`."""
    scoring: dict[str, Any]
    """The run's ``[reward]`` terms of :data:`~hmp.sim.reward.SCORING`."""
    teacher: str = "path"
    """The run's ``[train] teacher``: whom a diagnosis sets the network against."""
    source: str = "the network"
    """Where it was read from, as a refusal names it."""

    def observing(self, config: SimConfig) -> SimConfig:
        """``config`` with the steps of the look-ahead scored by the training's reward, and the checkpoints
        shown as in training for a network that reads them: the task (crowd, robot, checkpoints, t_max)
        stays the evaluation's, the input and the judgement the network's own. An ablation trained with
        R_cp = 0 so picks its actions without the checkpoint reward wherever it is evaluated. A ``config`` of
        another time step or preferred speed than the training's is refused: the values would not hold."""
        self.discount.refuse_another_step(config, self.source)
        config = replace(config, reward=replace(config.reward, **self.scoring))
        if not self.net.config.checkpoints:
            return config
        return replace(config, checkpoints=replace(config.checkpoints, **self.checkpoint_view))


def picked(settings: object, names: Sequence[str]) -> dict[str, Any]:
    """The ``names`` of a settings dataclass as a dict: what a saved file holds of them."""
    return {name: getattr(settings, name) for name in names}


MODEL_FILE = "a model written by hmp train"
"""What a saved model is, as a refusal of another file names it."""


def save_model(
    path: Path, net: ValueNetwork, config: HmpConfig, dataset: dict[str, Any] | None = None
) -> None:
    """Write the run's variant, γ with its Δt and v_pref (``gamma``, ``dt_s``, ``v_pref_m_s``), checkpoint
    view and scoring reward with the network's K and weights, and what it was trained as (the whole config,
    and ``dataset``: the run's :func:`~hmp.learning.runs.dataset_record`), atomically."""
    buffer = io.BytesIO()
    view, scoring = picked(config.checkpoints, VIEW), picked(config.reward, SCORING)
    discount = asdict(config.discount(config.train.gamma))
    saved = {"variant": config.train.variant, "checkpoint_k": net.config.checkpoint_k,
             "checkpoint_view": view, "scoring_reward": scoring, **discount,
             "weights": cpu_weights(net), "config": config.as_json()}  # fmt: skip
    if dataset is not None:
        saved["dataset"] = dataset
    torch.save(saved, buffer)
    write_bytes(path, buffer.getvalue())


def load_model(path: Path) -> SavedModel:
    """A model written by :func:`save_model` (files from before K was saved have K = 2, from before the
    view was saved the paper's view, from before the reward was saved the paper's reward: every shipped
    network of those days was trained with it)."""
    saved = load_plain(path, MODEL_FILE, TrainError)
    variant, weights, k = saved.get("variant"), saved.get("weights"), saved.get("checkpoint_k", 2)
    if variant not in VARIANTS or not isinstance(weights, dict) or "gamma" not in saved:
        held = ", ".join(sorted(map(str, saved))) or "nothing"
        raise TrainError(f"{path}: not {MODEL_FILE} (variant {variant!r}; it holds {held})")
    try:
        net = network_from(variant, weights, int(k))
    except (RuntimeError, TypeError, ValueError) as exc:
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()] or [type(exc).__name__]
        reason = lines[min(1, len(lines) - 1)][:200]  # torch's first line is a heading: its next, the cause
        raise TrainError(f"{path}: its weights are not a {variant} network's ({reason})") from exc
    paper = picked(CheckpointConfig(), VIEW) | {"k": net.config.checkpoint_k}
    view = paper | saved.get("checkpoint_view", {})
    scoring = picked(RewardConfig(), SCORING) | saved.get("scoring_reward", {})
    taught_by = saved.get("config", {}).get("train", {}).get("teacher", "path")  # files before it: the path's
    return SavedModel(net, saved_discount(saved), view, scoring, taught_by, str(path))


def saved_discount(saved: dict[str, Any]) -> Discount:
    """A model file's γ with the Δt and v_pref beside it. A file from before they were kept there takes
    them from the training config it holds, and one from before files held a config the paper's (every
    network shipped then was trained with them, as their records in ``reports/models/`` say)."""
    trained = with_defaults(saved.get("config", {}), SimConfig().simulation)
    dt_s = saved.get("dt_s", trained["crowd"]["dt_s"])
    v_pref_m_s = saved.get("v_pref_m_s", trained["robot"]["v_pref_m_s"])
    return Discount(float(saved["gamma"]), float(dt_s), float(v_pref_m_s))


def saved_identity(path: Path) -> dict[str, Any]:
    """What a model file says it is, read as data: its ``variant`` and, in files written since they kept
    them, its ``config`` and ``dataset``."""
    saved = load_plain(path, MODEL_FILE, TrainError)
    return {key: saved[key] for key in ("variant", "config", "dataset") if key in saved}


def load_greedy_policy(path: Path, device: str = "cpu") -> ValuePolicy:
    """A saved model's greedy policy (ε = 0), its values on ``device`` (cpu, cuda or auto), for the calling
    thread to run episodes with (on one thread: :func:`~hmp.learning.threads.start_episode_worker`)."""
    start_episode_worker()
    model = load_model(path)
    return ValuePolicy(network_value(model.net, resolve_device(device)), model.discount)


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

    def observing(self, config: SimConfig) -> SimConfig:
        return load_model(self.checkpoint).observing(config)


def policy_source(text: str, device: str = "cpu") -> PolicySource:
    """A policy as the CLI takes it, its values on ``device``: a baseline (``orca``, ``path``,
    ``orca-goal``), a shipped network by name (``hmp-drl``: ``reports/models/hmp-drl.pt``), a saved model's
    path (named by its file), or ``NAME=CHECKPOINT``."""
    name, _, checkpoint = text.partition("=")
    if checkpoint:
        return TrainedPolicy(check_policy_name(name), Path(checkpoint), device)
    if name in POLICIES:
        return Baseline(name)
    if (SHIPPED / f"{name}.pt").is_file():
        return TrainedPolicy(name, SHIPPED / f"{name}.pt", device)
    if name.endswith(".pt") and Path(name).is_file():
        return TrainedPolicy(check_policy_name(Path(name).stem), Path(name), device)
    raise EvaluationError(
        f"unknown policy {name!r}: give a baseline ({', '.join(POLICIES)}), a shipped network "
        f"({shipped_list()}), a saved model's .pt file, or NAME=CHECKPOINT"
    )


def shipped_names() -> list[str]:
    """The networks shipped under ``reports/models/``, by name."""
    return sorted(p.stem for p in SHIPPED.glob("*.pt"))


def shipped_list() -> str:
    """The shipped networks as a refusal names them (``eb-cadrl, hmp-drl, …``, or ``none``)."""
    return ", ".join(shipped_names()) or "none"
