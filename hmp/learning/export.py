"""``hmp export onnx NAME``: a saved value network as one self-describing ONNX file, for a robot.

The graph is torch's own export (``torch.onnx.export``, its dynamo path) of the network's equations on
dense tensors (:class:`DenseValue`): batch norm in eval mode and the input standardisation go with it, and
``tests/test_onnx_planner.py`` holds the file's actions to ``hmp``'s.

What the planner needs beside the graph is in the file's ``metadata_props`` (:mod:`hmp.onnx_planner` names
the keys): the feature sizes, the per-step discount γ^(Δt·v_pref) with its γ, Δt and v_pref, the reward
and checkpoint view the look-ahead is scored and shown with, and the source file's sha256.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import warnings
from pathlib import Path
from typing import Any

import onnx
import torch
from onnx import helper
from torch import nn

from hmp.errors import EvaluationError, ExportError
from hmp.learning.model import ValueNetwork
from hmp.learning.saved import (
    SavedModel,
    TrainedPolicy,
    load_model,
    policy_source,
    saved_identity,
    shipped_list,
)
from hmp.onnx_planner import ENTITIES, FORMAT, ROBOT, VALUE
from hmp.sim.controllers import POLICIES
from pipeline.base.atomic import write_bytes

OPSET = 18
"""The operator set of torch's exporter (onnxruntime ≥ 1.14 runs it)."""
EXAMPLE_CANDIDATES, EXAMPLE_ROWS = 81, 12
"""The example shapes the export traces; both axes stay free (two sizes other than 0 and 1, which the
exporter would take for constants)."""


class DenseValue(nn.Module):
    """The value network's equations (5)-(7) for candidates that share their ``n`` entity rows, every row in
    use, on dense tensors: what ``torch.onnx.export`` can trace. :meth:`ValueNetwork.forward` packs the rows
    a mask leaves, whose data-dependent shapes the exporter cannot follow; the two agree to float rounding
    (``tests/test_onnx_planner.py``). ``n = 0`` gives no crowd feature, as there."""

    def __init__(self, net: ValueNetwork):
        super().__init__()
        self.net = net.eval()

    def forward(self, robot: torch.Tensor, entities: torch.Tensor) -> torch.Tensor:
        net = self.net
        robot, entities = net.inputs(robot, entities)
        a, n = entities.shape[0], entities.shape[1]
        pairs = torch.cat([robot[:, None, :].expand(a, n, robot.shape[-1]), entities], dim=-1)
        g = net.phi_g(pairs.reshape(a * n, pairs.shape[-1]))  # φ_g over every [s, w_i]
        width = g.shape[-1]
        mean_g = g.reshape(a, n, width).sum(dim=1) / max(n, 1)
        per_row_mean = mean_g[:, None, :].expand(a, n, width).reshape(a * n, width)
        score = net.psi_alpha(torch.cat([g, per_row_mean], dim=-1))
        alpha = torch.softmax(score.reshape(a, n), dim=1)  # ψ_α over [g_i, mean g], softmax over the rows
        crowd = (alpha[..., None] * net.psi_h(g).reshape(a, n, net.config.psi_h[-1])).sum(dim=1)
        return net.f_v(torch.cat([robot, crowd], dim=-1)).squeeze(-1)


def value_graph(net: ValueNetwork) -> onnx.ModelProto:
    """``(A,)`` values of robot ``(A, d_s)`` and entities ``(A, n, d_w)`` float32, A and n free, traced from
    :class:`DenseValue` by torch's exporter (its dynamo path, which ``onnxscript`` serves)."""
    cfg = net.config
    example = (
        torch.zeros(EXAMPLE_CANDIDATES, cfg.robot_features),
        torch.zeros(EXAMPLE_CANDIDATES, EXAMPLE_ROWS, cfg.entity_features),
    )
    candidates, rows = torch.export.Dim("candidates"), torch.export.Dim("rows")
    quiet = logging.getLogger("torch.onnx")  # "torchvision is not installed": nor is it needed
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):  # its progress lines
            warnings.simplefilter("ignore")  # "the axis name candidates will not be used": it is, twice
            program = torch.onnx.export(
                DenseValue(net),
                example,
                dynamo=True,
                dynamic_shapes=({0: candidates}, {0: candidates, 1: rows}),
                input_names=[ROBOT, ENTITIES],
                output_names=[VALUE],
                opset_version=OPSET,
            )
    finally:
        quiet.setLevel(level)
    assert program is not None
    return program.model_proto


def onnx_model(model: SavedModel, name: str, sha256: str, identity: dict[str, Any]) -> onnx.ModelProto:
    """``model``'s value network with what its planner needs in ``metadata_props``; ``sha256`` names the
    file it came from, ``identity`` is what that file says it is (:func:`~hmp.learning.saved.saved_identity`:
    its variant and the data it was trained on)."""
    cfg, discount = model.net.config, model.discount
    onnx_file = value_graph(model.net)
    onnx_file.doc_string = (
        f"V(s) of the {name} planner. Act with a = argmax_a R(s,a) + per_step_discount * V(s'_a) over the "
        "one-step look-ahead's candidates, V left out where the step ends the episode (hmp.onnx_planner)."
    )
    metadata = {
        "format": FORMAT,
        "name": name,
        "variant": str(identity["variant"]),
        "source_sha256": sha256,
        "robot_features": str(cfg.robot_features),
        "entity_features": str(cfg.entity_features),
        "checkpoint_k": str(cfg.checkpoint_k),
        "per_step_discount": repr(discount.per_step),
        "gamma": repr(discount.gamma),
        "dt_s": repr(discount.dt_s),
        "v_pref_m_s": repr(discount.v_pref_m_s),
        "checkpoint_view": json.dumps(model.checkpoint_view, sort_keys=True),
        "scoring_reward": json.dumps(model.scoring, sort_keys=True),
    }
    if "dataset" in identity:  # the manifest and splits hashes, in files written since they kept them
        metadata["dataset"] = json.dumps(identity["dataset"], sort_keys=True)
    helper.set_model_props(onnx_file, metadata)
    onnx.checker.check_model(onnx_file, full_check=True)
    return onnx_file


def exported_network(text: str) -> TrainedPolicy:
    """The saved network ``text`` names as every command does (a shipped name, a ``.pt`` path or
    ``NAME=CHECKPOINT``: :func:`~hmp.learning.saved.policy_source`); a baseline has no network to export."""
    networks = f"a shipped network ({shipped_list()}), a saved model's .pt file or NAME=CHECKPOINT"
    if text in POLICIES:
        raise ExportError(f"{text} is a baseline, not a network: there is nothing to export; give {networks}")
    try:
        source = policy_source(text)
    except EvaluationError as exc:
        if "=" in text or Path(text).is_file():
            raise  # a checkpoint with a name that cannot name it: that refusal says what is allowed
        raise ExportError(f"unknown network {text!r}: give {networks}") from exc
    assert isinstance(source, TrainedPolicy), source  # every name that is not a baseline is a network
    return source


def export_onnx(text: str, out: Path) -> Path:
    """Write the network ``text`` names to ``out`` (a ``.onnx`` path), atomically."""
    if out.suffix.lower() != ".onnx":
        raise ExportError(f"--out {out}: the export is an ONNX file; give a .onnx path")
    source = exported_network(text)
    model = load_model(source.checkpoint)
    identity = saved_identity(source.checkpoint)
    write_bytes(out, onnx_model(model, source.name, source.identity, identity).SerializeToString())
    return out
