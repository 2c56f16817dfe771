"""The folded value network as an onnxruntime session: the look-ahead's candidate values, faster on a CPU.

:mod:`hmp.learning.inference` folds batch norm and the input standardisation into the linear layers and
moves two layers to run once per candidate. This module writes the same folded float32 layers as an ONNX
graph, node by node (milliseconds, so a fold after every round of V-learning costs nothing), and runs it
in onnxruntime on one thread. Its MLAS kernels do the network's products 2-3 times as fast as torch's on
the 2-core AMD machine of ``bench/RESULTS.md`` ("bench/network.py: onnxruntime"), and the network is
~80 % of a collection or evaluation step. Values agree with the torch path to float32 rounding.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from onnx import NodeProto, TensorProto, ValueInfoProto, helper, numpy_helper

from hmp.learning.folding import Layer, fold
from hmp.learning.model import ValueNetwork
from hmp.onnx_planner import session

OPSET = 18
"""The operator set the graph is written in (onnxruntime ≥ 1.14 runs it)."""


class _Graph:
    """An ONNX graph under construction: initialisers and nodes with fresh names."""

    def __init__(self) -> None:
        self.nodes: list[NodeProto] = []
        self.weights: list[TensorProto] = []
        self._count = 0

    def name(self, stem: str) -> str:
        self._count += 1
        return f"{stem}_{self._count}"

    def const(self, array: np.ndarray, stem: str = "w") -> str:
        name = self.name(stem)
        self.weights.append(numpy_helper.from_array(np.ascontiguousarray(array), name))
        return name

    def op(self, op_type: str, *inputs: str, **attrs: int) -> str:
        out = self.name(op_type.lower())
        node = helper.make_node(op_type, list(inputs), [out], name=out)
        node.attribute.extend(helper.make_attribute(key, value) for key, value in attrs.items())
        self.nodes.append(node)
        return out

    def dense(self, x: str, weight: torch.Tensor, bias: torch.Tensor | None, relu: bool) -> str:
        """``relu(x Wᵀ + b)`` over the last axis of ``x`` (any rank): MatMul and Add, which onnxruntime
        fuses."""
        y = self.op("MatMul", x, self.const(weight.t().float().numpy()))
        if bias is not None:
            y = self.op("Add", y, self.const(bias.float().numpy()))
        return self.op("Relu", y) if relu else y

    def layers(self, x: str, layers: Sequence[Layer]) -> str:
        for weight, bias, relu in layers:
            x = self.dense(x, weight, bias, relu)
        return x


def _model(graph: _Graph, inputs: list[ValueInfoProto], output: str) -> bytes:
    value = helper.make_tensor_value_info(output, TensorProto.FLOAT, ["candidates"])
    proto = helper.make_graph(graph.nodes, "candidate_values", inputs, [value], graph.weights)
    model = helper.make_model(proto, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = 8
    return model.SerializeToString()


def value_graphs(net: ValueNetwork) -> tuple[bytes, bytes]:
    """Two ONNX models of ``net``'s eval-mode values: candidates with entity rows (robot ``(A, d_s)``,
    entities ``(A, n, d_w)``, n ≥ 1) and candidates that sense nothing (robot alone: no crowd feature)."""
    cfg = net.config
    ds, g_width = cfg.robot_features, cfg.phi_g[-1]
    layers = fold(net)
    phi_g, psi_h, psi_alpha, f_v = layers.phi_g, layers.psi_h, layers.psi_alpha, layers.f_v
    robot_in = helper.make_tensor_value_info("robot", TensorProto.FLOAT, ["candidates", ds])
    entities_in = helper.make_tensor_value_info(
        "entities", TensorProto.FLOAT, ["candidates", "rows", cfg.entity_features]
    )

    crowd = _Graph()
    rows_axis = crowd.const(np.array([1], np.int64), "axis")  # Unsqueeze's and the reductions' axis 1
    (w1, b1, _), *phi_rest = phi_g
    robot_share = crowd.dense("robot", w1[:, :ds], b1, False)  # φ_g's first layer's robot columns, once
    rows = crowd.dense("entities", w1[:, ds:], None, False)  # (A, n, ·): its entity columns, per row
    g = crowd.op("Relu", crowd.op("Add", rows, crowd.op("Unsqueeze", robot_share, rows_axis)))
    g = crowd.layers(g, phi_rest)
    *h_hidden, (wh, bh, _) = psi_h
    h = crowd.layers(g, h_hidden)
    mean_g = crowd.op("ReduceMean", g, rows_axis, keepdims=1)  # (A, 1, ·)
    (wa, ba, _), *alpha_rest = psi_alpha
    share = crowd.dense(mean_g, wa[:, g_width:], ba, False)  # ψ_α's mean-g half, once per candidate
    a = crowd.op("Relu", crowd.op("Add", crowd.dense(g, wa[:, :g_width], None, False), share))
    alpha = crowd.op("Softmax", crowd.layers(a, alpha_rest), axis=1)  # (A, n, 1)
    summed = crowd.op("ReduceSum", crowd.op("Mul", alpha, h), rows_axis, keepdims=0)
    weighted = crowd.dense(summed, wh, bh, False)  # ψ_h's output layer after the sum: the weights sum to one
    x = crowd.layers(crowd.op("Concat", "robot", weighted, axis=1), f_v)
    out = crowd.op("Squeeze", x, rows_axis)
    with_rows = _model(crowd, [robot_in, entities_in], out)

    alone = _Graph()  # no rows: f_v of [s, 0], its first layer's robot columns alone
    (wv, bv, relu), *value_rest = f_v
    x = alone.layers(alone.dense("robot", wv[:, :ds], bv, relu), value_rest)
    out = alone.op("Squeeze", x, alone.const(np.array([1], np.int64), "axis"))
    return with_rows, _model(alone, [robot_in], out)


class OnnxValue:
    """``(A,)`` float32 values of candidates that share their entity rows, through onnxruntime; the same
    calls as :class:`~hmp.learning.inference.FastValue` (torch tensors in and out)."""

    def __init__(self, net: ValueNetwork):
        self.config = net.config
        with_rows, alone = value_graphs(net)
        self._rows, self._alone = session(with_rows), session(alone)

    def __call__(self, robot: torch.Tensor, entities: torch.Tensor) -> torch.Tensor:
        return self.many([(robot, entities)])[0]

    def many(self, scenes: Sequence[tuple[torch.Tensor, torch.Tensor]]) -> list[torch.Tensor]:
        """Each scene's values, one run each (a batch would change the products' blocking, and with it
        the last bits)."""
        cfg = self.config
        out = []
        for robot, entities in scenes:
            r = np.ascontiguousarray(robot[:, : cfg.robot_features].numpy(), dtype=np.float32)
            if entities.shape[1]:
                e = np.ascontiguousarray(entities[..., : cfg.entity_features].numpy(), dtype=np.float32)
                (v,) = self._rows.run(None, {"robot": r, "entities": e})
            else:
                (v,) = self._alone.run(None, {"robot": r})
            out.append(torch.from_numpy(v))
        return out
