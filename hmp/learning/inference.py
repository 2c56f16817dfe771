"""Fast values of the look-ahead's candidates: the eval-mode value network folded for one step's 81.

Batch norm folds into the linear layers, ψ_α's first layer splits so that its mean-g half runs once per
candidate, and ψ_h's output layer moves after the attention sum (it is affine and the weights sum to one),
so it runs once per candidate too. :func:`network_value` is what the policy calls.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from hmp.errors import ModelError
from hmp.learning.model import ValueNetwork
from hmp.learning.policy import ValueFunction


def _linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, relu: bool) -> torch.Tensor:
    """``relu(x Wᵀ + b)`` through the public ``F.linear`` (oneDNN's private fused op measured no faster in
    float32: within ±6 % over three runs, 81 candidates × 33 rows)."""
    y = F.linear(x, weight, None if bias is None else bias.to(x.dtype))
    return y.relu_() if relu else y


def _folded(layers: nn.Sequential) -> list[tuple[torch.Tensor, torch.Tensor, bool]]:
    """``(W, b, relu)`` per linear layer with the eval-mode batch norm after it folded in, in float64:
    ``γ (Wx + b − μ) / √(σ² + ε) + β`` is ``W'x + b'``."""
    out = []
    modules = list(layers)
    for i, linear in enumerate(modules):
        if not isinstance(linear, nn.Linear):
            continue
        weight, bias = linear.weight.detach().double(), linear.bias.detach().double()
        after = modules[i + 1] if i + 1 < len(modules) else None
        if isinstance(after, nn.BatchNorm1d):
            assert after.running_mean is not None and after.running_var is not None
            scale = after.weight.detach().double() / torch.sqrt(after.running_var.double() + after.eps)
            weight = weight * scale[:, None]
            bias = (bias - after.running_mean.double()) * scale + after.bias.detach().double()
        relu = any(isinstance(m, nn.ReLU) for m in modules[i + 1 : i + 3])  # after the norm, or right after
        out.append((weight, bias, relu))
    return out


def _standardised(
    weight: torch.Tensor, bias: torch.Tensor, relu: bool, shift: torch.Tensor, scale: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """``W (x - shift) / scale + b`` as ``W' x + b'`` over the first ``len(shift)`` input columns."""
    n = len(shift)
    weight, bias = weight.clone(), bias.clone()
    bias -= weight[:, :n] @ (shift / scale)
    weight[:, :n] /= scale
    return weight, bias, relu


def _cast(t: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    return t.to(dtype).contiguous()


def _cast_layers(
    layers: list[tuple[torch.Tensor, torch.Tensor, bool]], dtype: torch.dtype
) -> list[tuple[torch.Tensor, torch.Tensor, bool]]:
    """Per-row layers: weights in ``dtype``, biases in float32 (added before the output's rounding)."""
    return [(_cast(w, dtype), _cast(b), relu) for w, b, relu in layers]


class FastValue:
    """The eval-mode :class:`ValueNetwork` for candidates that share their entity rows (no mask), made fast.

    Batch norm is folded into the linear layers; the weights are cast to ``dtype`` once. Precision is kept
    where bf16 would lose it: the robot's features (d_g is up to hundreds of metres, while candidates differ
    by centimetres) enter φ_g and f_v centred on the candidates' mean, the centre's share going into a
    float32 bias; ψ_α's mean-g half, ψ_h's output layer and the softmax run in float32, once per candidate.
    ψ_h's output layer is affine and the attention weights sum to one, so it applies after the sum:
    ``Σ α_i (W h_i + b) = W Σ α_i h_i + b``.
    """

    def __init__(self, net: ValueNetwork, dtype: torch.dtype):
        cfg = net.config
        self.config, self.dtype = cfg, dtype
        ds, g = cfg.robot_features, cfg.phi_g[-1]
        phi_g, psi_h, psi_alpha, f_v = (_folded(m) for m in (net.phi_g, net.psi_h, net.psi_alpha, net.f_v))
        # The input standardisation (x - shift) / scale is affine: it folds into the first layers' columns.
        (robot_shift, robot_scale), (entity_shift, entity_scale) = net.standardisation()
        shift = torch.cat([robot_shift, entity_shift]).double()
        scale = torch.cat([robot_scale, entity_scale]).double()
        phi_g[0] = _standardised(*phi_g[0], shift, scale)
        f_v[0] = _standardised(*f_v[0], shift[:ds], scale[:ds])
        (w1, b1, _), *phi_rest = phi_g
        self.phi_first = (_cast(w1, dtype), _cast(w1[:, :ds]), _cast(b1))
        self.phi_rest = _cast_layers(phi_rest, dtype)
        *h_hidden, (wh, bh, _) = psi_h
        self.h_hidden = _cast_layers(h_hidden, dtype)
        self.h_out = (_cast(wh), _cast(bh))
        (wa, ba, _), *alpha_rest = psi_alpha
        self.alpha_g, self.alpha_mean = _cast(wa[:, :g], dtype), (_cast(wa[:, g:]), _cast(ba))
        self.alpha_rest = _cast_layers(alpha_rest, dtype)
        (wv, bv, _), *value_rest = f_v
        self.value_first = (_cast(wv, dtype), _cast(wv[:, :ds]), _cast(bv))
        self.value_rest = _cast_layers(value_rest, dtype)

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
        cfg, dtype = self.config, self.dtype
        with torch.inference_mode():
            robot = robot[:, : cfg.robot_features].float()
            entities = entities[..., : cfg.entity_features].float()
            count, n = entities.shape[:2]
            centre = robot.mean(dim=0)
            offset = robot - centre  # small, so bf16 keeps the candidates' differences
            weighted = robot.new_zeros(count, cfg.psi_h[-1])
            if n:
                w1, w1_robot, b1 = self.phi_first
                pairs = torch.cat([offset[:, None, :].expand(count, n, -1), entities], dim=-1)
                g = _linear(pairs.view(count * n, -1).to(dtype), w1, F.linear(centre, w1_robot, b1), True)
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
                    a = _linear(a, *layer)
                alpha = torch.softmax(a.view(count, n).float(), dim=1)
                summed = torch.bmm(alpha[:, None, :].to(dtype), h.view(count, n, -1)).squeeze(1)
                weighted = F.linear(summed.float(), *self.h_out)
            wv, wv_robot, bv = self.value_first
            x = torch.cat([offset, weighted], dim=-1).to(dtype)
            x = _linear(x, wv, F.linear(centre, wv_robot, bv), True)
            for layer in self.value_rest:
                x = _linear(x, *layer)
            return x.squeeze(-1).float()


def fold_for_inference(net: ValueNetwork, dtype: torch.dtype = torch.float32) -> FastValue:
    """The fast candidate evaluator of ``net``'s current weights and batch-norm statistics; fold again
    after the weights change.

    float32 by default: one step's candidates differ in value by ~0.004 (a 0.75 m step of a ~2.5 value),
    below bf16's resolution at that size, and bf16 values picked another action than the network's in 35 %
    of the steps of an ORCA-driven episode (float32: all the same). ``torch.bfloat16`` stays available for
    machines with bf16 matrix units; ``bench/network.py`` measures its speed and error."""
    return FastValue(net, dtype)


def candidate_values(fast: FastValue, robot_states: np.ndarray, entity_states: np.ndarray) -> np.ndarray:
    """``(A,)`` float64 values of the look-ahead's candidates, ``(A, d)`` and ``(A, n, 11)`` numpy arrays."""
    if robot_states.ndim != 2 or entity_states.ndim != 3 or len(robot_states) != len(entity_states):
        raise ModelError(
            f"need (A, d) robot and (A, n, 11) entity states, got {robot_states.shape}, {entity_states.shape}"
        )
    robot = torch.from_numpy(np.asarray(robot_states, dtype=np.float32))
    entities = torch.from_numpy(np.asarray(entity_states, dtype=np.float32))
    return fast(robot, entities).numpy().astype(np.float64)


def network_value(net: ValueNetwork) -> ValueFunction:
    """The look-ahead's value function of ``net`` as it is now: the 81 candidates through the folded
    float32 network."""
    fast = fold_for_inference(net)
    return lambda robot, entities: candidate_values(fast, robot, entities)
