"""Fast values of the look-ahead's candidates: the eval-mode value network folded for one step's 81.

Batch norm folds into the linear layers, ψ_α's first layer splits so that its mean-g half runs once per
candidate, and ψ_h's output layer moves after the attention sum (it is affine and the weights sum to one),
so it runs once per candidate too. :func:`network_value` is what the policy calls; it can run the same
folded layers through onnxruntime instead (:mod:`hmp.learning.onnx_values`), as training's collection does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

from hmp.errors import ModelError
from hmp.learning.device import CPU
from hmp.learning.folding import Layer, fold
from hmp.learning.model import ValueNetwork
from hmp.learning.onnx_values import OnnxValue

FirstLayer = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
"""A first layer: its weight, the weight's robot columns (for the centre's share) and its bias."""


def _linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, relu: bool) -> torch.Tensor:
    """``relu(x Wᵀ + b)`` through the public ``F.linear`` (oneDNN's private fused op measured no faster in
    float32: within ±6 % over three runs, 81 candidates × 33 rows)."""
    y = F.linear(x, weight, None if bias is None else bias.to(x.dtype))
    return y.relu_() if relu else y


def _by_scene(x: torch.Tensor, layer: Layer, rows: list[int]) -> torch.Tensor:
    """A layer over scenes stacked (``rows`` of ``x`` each). A layer of one output is a matrix-vector
    product, whose sums MKL orders by the number of rows, so it runs on each scene's rows as they would
    alone; every wider layer's rows come out the same in any batch."""
    weight, bias, relu = layer
    if len(weight) > 1 or len(rows) == 1:
        return _linear(x, weight, bias, relu)
    return torch.cat([_linear(part, weight, bias, relu) for part in x.split(rows)])


def _cast(t: torch.Tensor, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    return t.to(device=device, dtype=dtype).contiguous()


def _cast_layers(layers: list[Layer], dtype: torch.dtype, device: torch.device) -> list[Layer]:
    """Per-row layers: weights in ``dtype``, biases in float32 (added before the output's rounding)."""
    return [(_cast(w, dtype, device), _cast(b, torch.float32, device), relu) for w, b, relu in layers]


class FastValue:
    """The eval-mode :class:`ValueNetwork` for candidates that share their entity rows (no mask), made fast.

    Batch norm is folded into the linear layers; the weights are cast to ``dtype`` once. Precision is kept
    where bf16 would lose it: the robot's features (d_g is up to hundreds of metres, while candidates differ
    by centimetres) enter φ_g and f_v centred on the candidates' mean, the centre's share going into a
    float32 bias; ψ_α's mean-g half, ψ_h's output layer and the softmax run in float32, once per candidate.
    ψ_h's output layer is affine and the attention weights sum to one, so it applies after the sum:
    ``Σ α_i (W h_i + b) = W Σ α_i h_i + b``.
    """

    def __init__(self, net: ValueNetwork, dtype: torch.dtype, device: torch.device = CPU):
        cfg = net.config
        self.config, self.dtype, self.device = cfg, dtype, device
        ds, g = cfg.robot_features, cfg.phi_g[-1]
        layers = fold(net)
        phi_g, psi_h, psi_alpha, f_v = layers.phi_g, layers.psi_h, layers.psi_alpha, layers.f_v

        def fp32(t: torch.Tensor) -> torch.Tensor:
            return _cast(t, torch.float32, device)

        def first(w: torch.Tensor, b: torch.Tensor) -> FirstLayer:
            """A first layer: all its weights in ``dtype``, the robot columns and bias in float32."""
            return _cast(w, dtype, device), fp32(w[:, :ds]), fp32(b)

        (w1, b1, _), *phi_rest = phi_g
        self.phi_first = first(w1, b1)
        self.phi_rest = _cast_layers(phi_rest, dtype, device)
        *h_hidden, (wh, bh, _) = psi_h
        self.h_hidden = _cast_layers(h_hidden, dtype, device)
        self.h_out = (fp32(wh), fp32(bh))
        (wa, ba, _), *alpha_rest = psi_alpha
        self.alpha_g, self.alpha_mean = _cast(wa[:, :g], dtype, device), (fp32(wa[:, g:]), fp32(ba))
        self.alpha_rest = _cast_layers(alpha_rest, dtype, device)
        (wv, bv, _), *value_rest = f_v
        self.value_first = first(wv, bv)
        self.value_rest = _cast_layers(value_rest, dtype, device)

    def multiply_adds(self, rows: float) -> float:
        """Multiply-adds of one candidate's value with ``rows`` entity rows: what bounds its speed."""
        per_row = [self.phi_first[0], *(w for w, _, _ in self.phi_rest + self.h_hidden + self.alpha_rest)]
        per_row.append(self.alpha_g)
        once = [self.alpha_mean[0], self.h_out[0], self.value_first[0], *(w for w, _, _ in self.value_rest)]
        attention = rows * self.h_out[0].shape[1]  # the α-weighted sum of the rows' ψ_h features
        return rows * sum(w.numel() for w in per_row) + sum(w.numel() for w in once) + attention

    def __call__(self, robot: torch.Tensor, entities: torch.Tensor) -> torch.Tensor:
        """``(A,)`` float32 values of robot ``(A, ≥ d_s)`` and entities ``(A, n, ≥ d_w)``, all rows in use.

        Any batch gives the network's values; the centring keeps bf16 precise when the robot states are
        near one another, as one step's candidates are."""
        return self.many([(robot, entities)])[0]

    def many(self, scenes: Sequence[tuple[torch.Tensor, torch.Tensor]]) -> list[torch.Tensor]:
        """The values of several scenes' candidates (lockstep environments), as ``self(robot, entities)``
        gives each: bit for bit, since every layer treats its rows alone (each scene keeps its own centre)
        and scenes with the same number of entity rows go through one pass together."""
        out: list[torch.Tensor] = [torch.empty(0)] * len(scenes)
        groups: dict[int, list[int]] = {}
        for i, (_, entities) in enumerate(scenes):
            groups.setdefault(entities.shape[1], []).append(i)
        with torch.inference_mode():
            for members in groups.values():
                robots = [scenes[i][0][:, : self.config.robot_features].float() for i in members]
                entities = torch.cat([scenes[i][1][..., : self.config.entity_features] for i in members])
                values = self._values(robots, entities.float().to(self.device)).cpu()
                for i, part in zip(members, values.split([len(r) for r in robots]), strict=True):
                    out[i] = part
        return out

    def _values(self, robots: list[torch.Tensor], entities: torch.Tensor) -> torch.Tensor:
        """Values of scenes' candidates stacked (``robots`` one ``(A_s, d_s)`` per scene, ``entities``
        ``(Σ A_s, n, d_w)`` on the device), each scene centred on the mean of its own candidates."""
        cfg, dtype = self.config, self.dtype
        sizes = [len(r) for r in robots]
        centres = [r.mean(dim=0) for r in robots]
        offset = torch.cat([r - c for r, c in zip(robots, centres, strict=True)]).to(self.device)
        centres = [c.to(self.device) for c in centres]
        count, n = entities.shape[:2]

        def centred(x: torch.Tensor, layer: FirstLayer, rows: int) -> torch.Tensor:
            """A first layer with ReLU, its bias the centre's share (one per scene, each over ``rows`` rows
            per candidate): one scene broadcasts it, several take it row by row, with the same sums."""
            weight, weight_robot, bias = layer
            shares = [F.linear(c, weight_robot, bias) for c in centres]
            if len(shares) == 1:
                return _linear(x, weight, shares[0], True)
            per_row = torch.stack(shares).repeat_interleave(torch.tensor(sizes, device=self.device) * rows, 0)
            return torch.addmm(per_row.to(x.dtype), x, weight.t()).relu_()

        weighted = offset.new_zeros(count, cfg.psi_h[-1])
        if n:
            pairs = torch.cat([offset[:, None, :].expand(count, n, -1), entities], dim=-1)
            pairs = pairs.view(count * n, -1).to(dtype)
            g = centred(pairs, self.phi_first, n)
            for layer in self.phi_rest:
                g = _linear(g, *layer)
            h = g
            for layer in self.h_hidden:
                h = _linear(h, *layer)
            mean_g = g.view(count, n, -1).sum(dim=1).float().div_(n)
            share = F.linear(mean_g, *self.alpha_mean).to(dtype)  # ψ_α's mean-g half, per candidate
            a = (_linear(g, self.alpha_g, None, False).view(count, n, -1) + share[:, None]).relu_()
            a = a.view(count * n, -1)
            for layer in self.alpha_rest:
                a = _by_scene(a, layer, [size * n for size in sizes])
            alpha = torch.softmax(a.view(count, n).float(), dim=1)
            summed = torch.bmm(alpha[:, None, :].to(dtype), h.view(count, n, -1)).squeeze(1)
            weighted = F.linear(summed.float(), *self.h_out)
        x = torch.cat([offset, weighted], dim=-1).to(dtype)
        x = centred(x, self.value_first, 1)
        for layer in self.value_rest:
            x = _by_scene(x, layer, sizes)
        return x.squeeze(-1).float()


def fold_for_inference(
    net: ValueNetwork, dtype: torch.dtype = torch.float32, device: torch.device = CPU
) -> FastValue:
    """The fast candidate evaluator of ``net``'s current weights and batch-norm statistics, on ``device``;
    fold again after the weights change.

    float32 by default: one step's candidates differ in value by ~0.004 (a 0.75 m step of a ~2.5 value),
    below bf16's resolution at that size, and bf16 values picked another action than the network's in 35 %
    of the steps of an ORCA-driven episode (float32: all the same). ``torch.bfloat16`` stays available for
    machines with bf16 matrix units; ``bench/network.py`` measures its speed and error."""
    return FastValue(net, dtype, device)


def _as_tensors(robot_states: np.ndarray, entity_states: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    if robot_states.ndim != 2 or entity_states.ndim != 3 or len(robot_states) != len(entity_states):
        raise ModelError(
            f"need (A, d) robot and (A, n, 11) entity states, got {robot_states.shape}, {entity_states.shape}"
        )
    robot = torch.from_numpy(np.asarray(robot_states, dtype=np.float32))
    return robot, torch.from_numpy(np.asarray(entity_states, dtype=np.float32))


@dataclass(frozen=True)
class CandidateValues:
    """The look-ahead's value function over a folded network (torch's :class:`FastValue` or onnxruntime's
    :class:`~hmp.learning.onnx_values.OnnxValue`): numpy candidates in, float64 values out, one scene at a
    time or several in one pass (:meth:`many`, what lockstep collection batches)."""

    fast: FastValue | OnnxValue

    def __call__(self, robot_states: np.ndarray, entity_states: np.ndarray) -> np.ndarray:
        """``(A,)`` values of ``(A, d)`` robot and ``(A, n, 11)`` entity states."""
        return self.many([(robot_states, entity_states)])[0]

    def many(self, scenes: Sequence[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
        """Each scene's values, the same as one call each."""
        values = self.fast.many([_as_tensors(robot, entities) for robot, entities in scenes])
        return [v.numpy().astype(np.float64) for v in values]


def network_value(net: ValueNetwork, device: torch.device = CPU, runtime: str = "torch") -> CandidateValues:
    """The look-ahead's value function of ``net`` as it is now: the folded float32 network on ``device``,
    through torch or, on the CPU with ``runtime`` onnxruntime, through onnxruntime (2-3 times torch's
    speed there, the same values to float32 rounding: bench/RESULTS.md)."""
    if runtime == "onnxruntime" and device.type == "cpu":
        return CandidateValues(OnnxValue(net))
    return CandidateValues(fold_for_inference(net, device=device))
