"""The eval-mode value network as plain linear layers: batch norm and the input standardisation folded in.

Both fast evaluators of the look-ahead's candidates start here: :class:`hmp.learning.inference.FastValue`
(torch) and :class:`hmp.learning.onnx_values.OnnxValue` (onnxruntime). Folding is exact algebra in float64;
each evaluator casts the result once.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from hmp.learning.model import ValueNetwork

Layer = tuple[torch.Tensor, torch.Tensor, bool]
"""A folded linear layer: weight, bias, and whether a ReLU follows."""


def folded_layers(layers: nn.Sequential) -> list[Layer]:
    """``(W, b, relu)`` per linear layer with the eval-mode batch norm after it folded in, in float64:
    ``γ (Wx + b − μ) / √(σ² + ε) + β`` is ``W'x + b'``."""
    out = []
    modules = list(layers)
    for i, linear in enumerate(modules):
        if not isinstance(linear, nn.Linear):
            continue
        weight, bias = linear.weight.detach().cpu().double(), linear.bias.detach().cpu().double()
        after = modules[i + 1] if i + 1 < len(modules) else None
        if isinstance(after, nn.BatchNorm1d):
            assert after.running_mean is not None and after.running_var is not None
            var, mean = after.running_var.cpu().double(), after.running_mean.cpu().double()
            scale = after.weight.detach().cpu().double() / torch.sqrt(var + after.eps)
            weight = weight * scale[:, None]
            bias = (bias - mean) * scale + after.bias.detach().cpu().double()
        relu = any(isinstance(m, nn.ReLU) for m in modules[i + 1 : i + 3])  # after the norm, or right after
        out.append((weight, bias, relu))
    return out


def _standardised(
    weight: torch.Tensor, bias: torch.Tensor, relu: bool, shift: torch.Tensor, scale: torch.Tensor
) -> Layer:
    """``W (x - shift) / scale + b`` as ``W' x + b'`` over the first ``len(shift)`` input columns."""
    n = len(shift)
    weight, bias = weight.clone(), bias.clone()
    bias -= weight[:, :n] @ (shift / scale)
    weight[:, :n] /= scale
    return weight, bias, relu


@dataclass(frozen=True)
class FoldedNetwork:
    """The four MLPs of equations (5)-(7) as float64 layers on the CPU, reading the raw features."""

    phi_g: list[Layer]
    psi_h: list[Layer]
    psi_alpha: list[Layer]
    f_v: list[Layer]


def fold(net: ValueNetwork) -> FoldedNetwork:
    """``net``'s current weights and batch-norm statistics as :class:`FoldedNetwork`: the input
    standardisation ``(x - shift) / scale`` is affine, so it folds into φ_g's and f_v's first layers."""
    ds = net.config.robot_features
    phi_g, psi_h, psi_alpha, f_v = (folded_layers(m) for m in (net.phi_g, net.psi_h, net.psi_alpha, net.f_v))
    (robot_shift, robot_scale), (entity_shift, entity_scale) = net.standardisation()
    shift = torch.cat([robot_shift, entity_shift]).double().cpu()
    scale = torch.cat([robot_scale, entity_scale]).double().cpu()
    phi_g[0] = _standardised(*phi_g[0], shift, scale)
    f_v[0] = _standardised(*f_v[0], shift[:ds], scale[:ds])
    return FoldedNetwork(phi_g, psi_h, psi_alpha, f_v)
