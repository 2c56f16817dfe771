"""The attention value network V(s) of SARL, EB-CADRL and HMP-DRL: one class, features switched on or off.

In the paper's terms, for a joint state of the robot's self state s (with the checkpoint features f_cp in
HMP-DRL) and entity states w_1 … w_n (with the one-hot type in EB-CADRL and HMP-DRL):

- φ_g (25, 300, 200) embeds each pair ``[s, w_i]`` into g_i (ReLU after its last layer too, as SARL's
  ``mlp1``);
- ψ_h (200, 200, 100) turns g_i into the feature h_i;
- ψ_α (400, 200, 200, 1) scores ``[g_i, mean_k g_k]``, the mean over the scene's entities standing for the
  crowd as a whole; a softmax over the entities gives the attention weights α_i;
- f_v (114, 350, 250, 200, 1) maps ``[s, Σ_i α_i h_i]`` to V.

Batch norm sits after every hidden linear layer, before its ReLU; the output layers (h_i, the score and V)
are plain linear, as in SARL's ``mlp``. SARL is the network without types and checkpoints (pairs of 6 + 7
= 13, f_v input 106), EB-CADRL adds the types (6 + 11 = 17, 106), HMP-DRL both (14 + 11 = 25, 114): the
network reads the first features of the env's observation (:mod:`hmp.sim.env`) that its variant uses.

Scenes have different entity counts, so the observation is padded and masked: the entity rows in use are
packed before the per-entity MLPs, so padding takes no part in the batch statistics, the mean, the softmax
or the sum, whatever it holds. A scene without entities gets a zero crowd feature.

Acting evaluates the 81 look-ahead candidates of one step, all with the same rows. :func:`fold_for_inference`
builds :class:`FastValue` for that: batch norm folded into the linear layers before it, bf16 weights cast
once, ψ_α's first layer split so that its mean-g half runs once per candidate, and ψ_h's output layer moved
after the attention sum (it is affine and the weights sum to one), so it runs once per candidate too.
:func:`candidate_values` is the numpy entry point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from hmp.errors import HmpError
from hmp.sim.checkpoints import FEATURES as CHECKPOINT_FEATURES
from hmp.sim.env import ENTITY_FEATURES, SELF_FEATURES

__all__ = [
    "PRESETS",
    "FastValue",
    "ModelConfig",
    "ModelError",
    "ValueNetwork",
    "candidate_values",
    "fold_for_inference",
    "preset",
]

ENTITY_STATE = 7
"""``[p_x, p_y, v_x, v_y, r, d, r + r_robot]``: the entity state without its one-hot type."""


class ModelError(HmpError):
    """A model was asked for with an unknown variant or inputs of the wrong shape."""


@dataclass(frozen=True)
class ModelConfig:
    """The value network's variant and layer sizes; defaults are HMP-DRL's, as in the paper."""

    entity_types: bool = True
    """Feed each entity's one-hot type (A, B, C, O): EB-CADRL and HMP-DRL."""
    checkpoints: bool = True
    """Feed the K checkpoint features with the self state: HMP-DRL."""
    checkpoint_k: int = 2
    """K: checkpoints in the self state (the env's ``checkpoints.k``)."""
    phi_g: tuple[int, ...] = (300, 200)
    """φ_g's layer widths after its input; the last is g_i's size."""
    psi_h: tuple[int, ...] = (200, 100)
    """ψ_h's layer widths after its input; the last is h_i's size."""
    psi_alpha: tuple[int, ...] = (200, 200)
    """ψ_α's hidden widths; its output is the scalar attention score."""
    f_v: tuple[int, ...] = (350, 250, 200)
    """f_v's hidden widths; its output is the scalar value."""

    def __post_init__(self) -> None:
        layers = (self.phi_g, self.psi_h, self.psi_alpha, self.f_v)
        if self.checkpoint_k < 1 or any(not widths or min(widths) < 1 for widths in layers):
            raise ModelError(f"need K ≥ 1 and at least one positive width per MLP, got {self}")

    @property
    def robot_features(self) -> int:
        """Self-state features read: ``[d_g, v_pref, θ, r, v_x, v_y]`` (+ 4K checkpoint features)."""
        return SELF_FEATURES + (CHECKPOINT_FEATURES * self.checkpoint_k if self.checkpoints else 0)

    @property
    def entity_features(self) -> int:
        """Entity features read: the 7 of the state (+ the 4 of the one-hot type)."""
        return ENTITY_FEATURES if self.entity_types else ENTITY_STATE

    @property
    def pair_features(self) -> int:
        """φ_g's input ``[s, w_i]``: 25 for HMP-DRL."""
        return self.robot_features + self.entity_features

    @property
    def value_features(self) -> int:
        """f_v's input ``[s, Σ α_i h_i]``: 114 for HMP-DRL."""
        return self.robot_features + self.psi_h[-1]


PRESETS = {
    "sarl": ModelConfig(entity_types=False, checkpoints=False),
    "eb-cadrl": ModelConfig(entity_types=True, checkpoints=False),
    "hmp-drl": ModelConfig(entity_types=True, checkpoints=True),
}
"""The paper's three policies: the same network with features switched off."""


def preset(name: str) -> ModelConfig:
    """The config of one of the paper's variants: ``sarl``, ``eb-cadrl`` or ``hmp-drl``."""
    if name not in PRESETS:
        raise ModelError(f"unknown model variant {name!r}; variants: {', '.join(PRESETS)}")
    return PRESETS[name]


def mlp(in_features: int, widths: tuple[int, ...], last_relu: bool) -> nn.Sequential:
    """Linear layers with batch norm + ReLU after each but the last (and after the last if ``last_relu``)."""
    layers: list[nn.Module] = []
    for i, width in enumerate(widths):
        layers.append(nn.Linear(in_features, width))
        if i < len(widths) - 1 or last_relu:
            layers += [nn.BatchNorm1d(width), nn.ReLU()]
        in_features = width
    return nn.Sequential(*layers)


class ValueNetwork(nn.Module):
    """V(s) for a batch of padded joint states (module docstring: the architecture)."""

    def __init__(self, config: ModelConfig = ModelConfig()):
        super().__init__()
        self.config = config
        g, h = config.phi_g[-1], config.psi_h[-1]
        self.phi_g = mlp(config.pair_features, config.phi_g, last_relu=True)
        self.psi_h = mlp(g, config.psi_h, last_relu=False)
        self.psi_alpha = mlp(2 * g, (*config.psi_alpha, 1), last_relu=False)
        self.f_v = mlp(config.robot_features + h, (*config.f_v, 1), last_relu=False)

    def forward(self, robot: torch.Tensor, entities: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``(B,)`` values of robot ``(B, ≥ d_s)``, entities ``(B, N, ≥ d_w)`` and mask ``(B, N)``."""
        cfg = self.config
        if robot.shape[-1] < cfg.robot_features or entities.shape[-1] < cfg.entity_features:
            raise ModelError(
                f"{cfg} reads {cfg.robot_features} robot and {cfg.entity_features} entity features, "
                f"got {tuple(robot.shape)} and {tuple(entities.shape)}"
            )
        dtype = self.f_v[0].weight.dtype  # the env's float64 arrays may come as they are
        robot, entities = robot[:, : cfg.robot_features].to(dtype), entities.to(dtype)
        mask = mask.bool()
        batch = robot.shape[0]
        scene, row = mask.nonzero(as_tuple=True)  # the rows in use, packed: padding never enters a layer
        weighted = robot.new_zeros(batch, cfg.psi_h[-1])  # a scene without entities: no crowd feature
        if len(scene):
            pairs = torch.cat([robot[scene], entities[scene, row, : cfg.entity_features]], dim=-1)
            g = self.phi_g(pairs)
            count = mask.sum(dim=1, keepdim=True).clamp(min=1).to(g.dtype)
            mean_g = g.new_zeros(batch, g.shape[-1]).index_add_(0, scene, g) / count
            score = self.psi_alpha(torch.cat([g, mean_g[scene]], dim=-1)).squeeze(-1)
            # Softmax over each scene's own rows; a scene with none softmaxes zeros and is masked out after.
            scores = torch.full(mask.shape, -torch.inf, dtype=g.dtype, device=g.device)
            scores = scores.index_put((scene, row), score).masked_fill(~mask.any(1, keepdim=True), 0.0)
            alpha = torch.softmax(scores, dim=1)[scene, row]
            attended = alpha[:, None] * self.psi_h(g)
            weighted = attended.new_zeros(weighted.shape).index_add_(0, scene, attended)  # autocast's dtype
        return self.f_v(torch.cat([robot, weighted], dim=-1)).squeeze(-1)


# -- fast inference over the look-ahead's candidates --------------------------------------------------------

_ONEDNN = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")


def _linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, relu: bool) -> torch.Tensor:
    """``relu(x Wᵀ + b)``: one oneDNN call with bias and ReLU fused where it is there (a float32 bias, so
    the bias adds before the output's rounding), else ``F.linear``."""
    if _ONEDNN:
        return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "relu" if relu else "none", [], "")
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
        out.append((weight, bias, isinstance(after, nn.BatchNorm1d)))
    return out


def _cast(t: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    return t.to(dtype).contiguous()


def _cast_layers(
    layers: list[tuple[torch.Tensor, torch.Tensor, bool]], dtype: torch.dtype
) -> list[tuple[torch.Tensor, torch.Tensor, bool]]:
    """Per-row layers: weights in ``dtype``, biases in float32 (added before the output's rounding)."""
    return [(_cast(w, dtype), _cast(b), relu) for w, b, relu in layers]


def bf16_supported() -> bool:
    """Whether this CPU runs bf16 matrix products natively (AVX-512 bf16 or AMX), so bf16 pays."""
    return _ONEDNN and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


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


def fold_for_inference(net: ValueNetwork, dtype: torch.dtype | None = None) -> FastValue:
    """The fast candidate evaluator of ``net``'s current weights and batch-norm statistics; ``dtype``
    defaults to bf16 where the CPU has it natively (:func:`bf16_supported`), else float32. Fold again
    after the weights change."""
    if dtype is None:
        dtype = torch.bfloat16 if bf16_supported() else torch.float32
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
