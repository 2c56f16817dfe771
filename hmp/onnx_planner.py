"""The trained planner where users run it: numpy and onnxruntime, no torch, no simulator.

    a = argmax_a  R(s, a) + γ^(Δt·v_pref) · V(s'_a),   V left out where the step ends the episode

as ``hmp`` acts (:class:`hmp.learning.policy.ValuePolicy`, greedy), with V from a file that
``python -m hmp export onnx NAME`` wrote and γ^(Δt·v_pref) from that file's metadata. The observation is
one step's look-ahead: every candidate action's next robot state, entity states, reward and end, as
:meth:`hmp.sim.env.CrowdNavEnv.lookahead` gives them (a robot computes them with its own predictor, at the
file's ``dt_s``, with its ``scoring_reward`` and ``checkpoint_view``). Of the project this imports only
:mod:`hmp.errors`, so that a robot needs numpy, onnxruntime and these two files.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
import onnxruntime as ort

from hmp.errors import ExportError, ModelError

ROBOT, ENTITIES, VALUE = "robot", "entities", "value"
"""The graph's inputs, ``(A, robot_features)`` and ``(A, n, entity_features)`` float32, and its ``(A,)``
output."""
FORMAT = "1"
"""The layout of graph and metadata this planner reads (``metadata_props["format"]``)."""
WRITER = "`python -m hmp export onnx`"
"""What writes the files this planner reads, as its refusals name it."""
NEEDED = ("format", "robot_features", "entity_features", "per_step_discount")
"""The metadata the planner acts with; the others (γ, Δt, v_pref, the reward, the source) describe."""


class Observation(Protocol):
    """One step's look-ahead over A candidate actions (:class:`hmp.sim.env.Lookahead` is one)."""

    @property
    def robot(self) -> np.ndarray:
        """``(A, ≥ robot_features)`` next self states."""

    @property
    def entities(self) -> np.ndarray:
        """``(A, n, ≥ entity_features)`` next entity states, every row in use."""

    @property
    def reward(self) -> np.ndarray:
        """``(A,)`` the step's reward."""

    @property
    def done(self) -> np.ndarray:
        """``(A,)`` bool: the step would end the episode, so no value follows it."""


def session(
    model: str | bytes, threads: int = 1, providers: Sequence[str] = ("CPUExecutionProvider",)
) -> ort.InferenceSession:
    """An onnxruntime session of ``model`` (a path or the bytes of one) on ``threads`` intra-op threads and
    one inter-op thread: the planner's, and the one ``hmp.learning.onnx_values`` values candidates with."""
    options = ort.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
    return ort.InferenceSession(model, options, providers=list(providers))


class OnnxPlanner:
    """The greedy look-ahead policy of an exported value network.

    One thread by default: one step's 81 candidates are what ``hmp`` values on one core, and a robot's
    other cores have other work; ``providers`` picks onnxruntime's execution providers (a GPU's, say)."""

    def __init__(
        self, path: str | Path, threads: int = 1, providers: Sequence[str] = ("CPUExecutionProvider",)
    ):
        path = Path(path)
        if not path.is_file():
            raise ExportError(f"{path}: no such file (an .onnx written by {WRITER} expected)")
        try:
            self.session = session(str(path), threads, providers)
        except Exception as exc:  # onnxruntime's failures to parse foreign bytes have no common base
            reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
            raise ExportError(f"{path}: not an ONNX file onnxruntime can run ({reason})") from exc
        self.metadata: dict[str, str] = dict(self.session.get_modelmeta().custom_metadata_map)
        missing = ", ".join(key for key in NEEDED if key not in self.metadata)
        if missing or self.metadata["format"] != FORMAT:
            why = f"no {missing} in its metadata" if missing else f"its format is {self.metadata['format']}"
            raise ExportError(f"{path}: not a planner of format {FORMAT} written by {WRITER} ({why})")
        self.robot_features = int(self.metadata["robot_features"])
        self.entity_features = int(self.metadata["entity_features"])
        self.per_step_discount = float(self.metadata["per_step_discount"])
        """γ^(Δt·v_pref) of the training, as the exporter computed it (``hmp.sim.config.Discount``)."""

    def values(self, robot: np.ndarray, entities: np.ndarray) -> np.ndarray:
        """``(A,)`` float64 V of ``(A, ≥ d_s)`` robot and ``(A, n, ≥ d_w)`` entity states (the leading
        features are those the network reads, as the env lays them out)."""
        if (
            robot.ndim != 2
            or entities.ndim != 3
            or len(robot) != len(entities)
            or robot.shape[1] < self.robot_features
            or entities.shape[2] < self.entity_features
        ):
            need = f"(A, ≥ {self.robot_features}) robot and (A, n, ≥ {self.entity_features}) entity states"
            raise ModelError(f"need {need}, got {robot.shape} and {entities.shape}")
        feed = {
            ROBOT: np.ascontiguousarray(robot[:, : self.robot_features], dtype=np.float32),
            ENTITIES: np.ascontiguousarray(entities[..., : self.entity_features], dtype=np.float32),
        }
        (value,) = self.session.run([VALUE], feed)
        return np.asarray(value, dtype=np.float64)

    def scores(self, look: Observation) -> np.ndarray:
        """``(A,)`` R(s, a) + γ^(Δt·v_pref)·V(s'_a), V left out where the step ends the episode (only the
        other candidates are valued, as ``hmp`` values them: their mean is the robot features' centre)."""
        done = np.asarray(look.done, dtype=bool)
        future, live = np.zeros(len(done)), ~done
        if live.any():
            future[live] = self.values(look.robot[live], look.entities[live])
        return np.asarray(look.reward, dtype=np.float64) + self.per_step_discount * future

    def act(self, look: Observation) -> int:
        """The index of the best candidate action (the first of equals, as ``np.argmax`` and ``hmp``)."""
        return int(np.argmax(self.scores(look)))
