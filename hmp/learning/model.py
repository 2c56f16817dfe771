"""The attention value network V(s) of SARL, EB-CADRL and HMP-DRL: one class, features switched on or off.

φ_g embeds each ``[s, w_i]``, ψ_h makes the feature h_i, ψ_α scores ``[g_i, mean g]`` for a softmax over
the entities, and f_v maps ``[s, Σ α_i h_i]`` to V, with batch norm before every hidden ReLU (or none:
``ModelConfig.batch_norm``). Padded entity rows are packed out before the per-entity layers. The
architecture in the paper's terms, and how the three variants read the observation: ``docs/learning.md``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from hmp.errors import ModelError
from hmp.sim.checkpoints import FEATURES as CHECKPOINT_FEATURES
from hmp.sim.env import ENTITY_FEATURES, SELF_FEATURES

__all__ = [
    "PRESETS",
    "ModelConfig",
    "ValueNetwork",
    "network_from",
    "per_row_values",
    "preset",
    "standardise_inputs",
]

_INPUT = ("_shift", "_scale")
ENTITY_STATE = 7
"""``[p_x, p_y, v_x, v_y, r, d, r + r_robot]``: the entity state without its one-hot type."""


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
    batch_norm: bool = True
    """Batch norm before every hidden ReLU, as the paper's code has it. Off: plain Linear + ReLU, whose
    outputs are the same in training and in acting (batch norm's batch and running statistics differ)."""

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


def mlp(in_features: int, widths: tuple[int, ...], last_relu: bool, batch_norm: bool = True) -> nn.Sequential:
    """Linear layers with (batch norm and) ReLU after each but the last (and the last if ``last_relu``)."""
    layers: list[nn.Module] = []
    for i, width in enumerate(widths):
        layers.append(nn.Linear(in_features, width))
        if i < len(widths) - 1 or last_relu:
            layers += [nn.BatchNorm1d(width), nn.ReLU()] if batch_norm else [nn.ReLU()]
        in_features = width
    return nn.Sequential(*layers)


class ValueNetwork(nn.Module):
    """V(s) for a batch of padded joint states (module docstring: the architecture)."""

    def __init__(self, config: ModelConfig = ModelConfig()):
        super().__init__()
        self.config = config
        g, h = config.phi_g[-1], config.psi_h[-1]
        norm = config.batch_norm
        self.phi_g = mlp(config.pair_features, config.phi_g, last_relu=True, batch_norm=norm)
        self.psi_h = mlp(g, config.psi_h, last_relu=False, batch_norm=norm)
        self.psi_alpha = mlp(2 * g, (*config.psi_alpha, 1), last_relu=False, batch_norm=norm)
        self.f_v = mlp(config.robot_features + h, (*config.f_v, 1), last_relu=False, batch_norm=norm)
        # Fixed input standardisation, (x - shift) / scale per feature: the identity unless fitted
        # (standardise_inputs); saved with the weights.
        for name, size in (("robot", config.robot_features), ("entity", config.entity_features)):
            self.register_buffer(f"{name}_shift", torch.zeros(size))
            self.register_buffer(f"{name}_scale", torch.ones(size))

    def standardisation(self) -> tuple[tuple[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
        """``(shift, scale)`` of the robot features and of the entity features."""
        return (
            (self.get_buffer("robot_shift"), self.get_buffer("robot_scale")),
            (self.get_buffer("entity_shift"), self.get_buffer("entity_scale")),
        )

    def inputs(self, robot: torch.Tensor, entities: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The features the variant reads, in the network's dtype, standardised."""
        cfg = self.config
        dtype = next(self.f_v.parameters()).dtype  # the env's float64 arrays may come as they are
        (robot_shift, robot_scale), (entity_shift, entity_scale) = self.standardisation()
        robot = (robot[:, : cfg.robot_features].to(dtype) - robot_shift) / robot_scale
        entities = (entities[..., : cfg.entity_features].to(dtype) - entity_shift) / entity_scale
        return robot, entities

    def forward(self, robot: torch.Tensor, entities: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``(B,)`` values of robot ``(B, ≥ d_s)``, entities ``(B, N, ≥ d_w)`` and mask ``(B, N)``."""
        cfg = self.config
        if robot.shape[-1] < cfg.robot_features or entities.shape[-1] < cfg.entity_features:
            raise ModelError(
                f"{cfg} reads {cfg.robot_features} robot and {cfg.entity_features} entity features, "
                f"got {tuple(robot.shape)} and {tuple(entities.shape)}"
            )
        robot, entities = self.inputs(robot, entities)
        mask = mask.bool()
        batch = robot.shape[0]
        scene, row = mask.nonzero(as_tuple=True)  # the rows in use, packed: padding never enters a layer
        weighted = robot.new_zeros(batch, cfg.psi_h[-1])  # a scene without entities: no crowd feature
        if len(scene):
            # Each layer below whose input is [a per-scene part, a per-row part] is linear, so the per-scene
            # part's product runs once per scene (Eq. (5)'s [s, w_i] and (6)'s [g_i, mean g]); ψ_h's last
            # layer is affine and a scene's α sum to one, so it runs after the α-weighted sum. The values are
            # the per-row formulation's (:func:`per_row_values`) to float rounding, at 3/4 of its work.
            g = self.phi_g[1:](split_linear(linear(self.phi_g, 0), robot, entities[scene, row], scene, 0))
            count = mask.sum(dim=1, keepdim=True).clamp(min=1).to(g.dtype)
            mean_g = g.new_zeros(batch, g.shape[-1]).index_add_(0, scene, g) / count
            score = self.psi_alpha[1:](split_linear(linear(self.psi_alpha, 0), g, mean_g, scene, 1))
            alpha = self._attention(score.squeeze(-1), scene, row, mask)
            hidden = self.psi_h[:-1](g)
            summed = hidden.new_zeros(batch, hidden.shape[-1]).index_add_(0, scene, alpha[:, None] * hidden)
            last = linear(self.psi_h, -1)
            weighted = F.linear(summed, last.weight) + last.bias * mask.any(dim=1, keepdim=True).to(g.dtype)
        return self.f_v(torch.cat([robot, weighted.to(robot.dtype)], dim=-1)).squeeze(-1)

    @staticmethod
    def _attention(
        score: torch.Tensor, scene: torch.Tensor, row: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """α of the packed rows: the softmax of ``score`` over each scene's own rows (a scene with none
        softmaxes zeros, and has no rows to take them)."""
        scores = torch.full(mask.shape, -torch.inf, dtype=score.dtype, device=score.device)
        scores = scores.index_put((scene, row), score).masked_fill(~mask.any(1, keepdim=True), 0.0)
        return torch.softmax(scores, dim=1)[scene, row]


def linear(layers: nn.Sequential, index: int) -> nn.Linear:
    """The linear layer at ``index`` of an :func:`mlp` (its first and last modules are linear)."""
    layer = layers[index]
    assert isinstance(layer, nn.Linear), layer
    return layer


def split_linear(
    layer: nn.Linear, first: torch.Tensor, second: torch.Tensor, scene: torch.Tensor, shared: int
) -> torch.Tensor:
    """``layer`` over each packed row's ``[first, second]`` where input ``shared`` (0 or 1) is per scene
    (one row per scene, ``scene`` naming each packed row's): its product runs once per scene."""
    width = first.shape[-1]
    weights = layer.weight[:, :width], layer.weight[:, width:]
    per_scene = F.linear((first, second)[shared], weights[shared], layer.bias)
    return F.linear((first, second)[1 - shared], weights[1 - shared]) + per_scene[scene]


def per_row_values(
    net: ValueNetwork, robot: torch.Tensor, entities: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """The network's values with every layer on every packed row as the paper writes it, term for term:
    the reference that :meth:`ValueNetwork.forward` is checked against (tests, ``bench/round.py``)."""
    robot, entities = net.inputs(robot, entities)
    mask = mask.bool()
    scene, row = mask.nonzero(as_tuple=True)
    weighted = robot.new_zeros(robot.shape[0], net.config.psi_h[-1])
    if len(scene):
        g = net.phi_g(torch.cat([robot[scene], entities[scene, row]], dim=-1))
        count = mask.sum(dim=1, keepdim=True).clamp(min=1).to(g.dtype)
        mean_g = g.new_zeros(robot.shape[0], g.shape[-1]).index_add_(0, scene, g) / count
        score = net.psi_alpha(torch.cat([g, mean_g[scene]], dim=-1)).squeeze(-1)
        attended = ValueNetwork._attention(score, scene, row, mask)[:, None] * net.psi_h(g)
        weighted = attended.new_zeros(weighted.shape).index_add_(0, scene, attended)
    return net.f_v(torch.cat([robot, weighted], dim=-1)).squeeze(-1)


def standardise_inputs(net: ValueNetwork, robot: np.ndarray, entities: np.ndarray, mask: np.ndarray) -> None:
    """Fit the network's input standardisation to states (the entity rows in use only): each feature's mean
    and standard deviation, a constant feature (v_pref, a radius) left unscaled."""
    cfg = net.config
    rows = entities[..., : cfg.entity_features][mask.astype(bool)]
    for (shift, scale), x in zip(net.standardisation(), (robot[:, : cfg.robot_features], rows), strict=True):
        std = x.std(axis=0) if len(x) else np.ones(x.shape[1])
        shift.copy_(torch.from_numpy(x.mean(axis=0) if len(x) else 0 * std))
        scale.copy_(torch.from_numpy(np.where(std > 1e-6, std, 1.0)))


def network_from(
    variant: str, weights: dict[str, torch.Tensor] | None = None, k: int = 2, batch_norm: bool | None = None
) -> ValueNetwork:
    """A variant's network for K checkpoint features (the run config's), in eval mode; with or without
    batch norm as ``batch_norm`` says, else as ``weights`` have it (the paper's, with, if none)."""
    if batch_norm is None:
        batch_norm = weights is None or any(key.endswith("running_mean") for key in weights)
    net = ValueNetwork(dataclasses.replace(preset(variant), checkpoint_k=k, batch_norm=batch_norm))
    if weights is not None:
        # Models saved before the input standardisation have none: the identity.
        net.load_state_dict({**{k: v for k, v in net.state_dict().items() if k.endswith(_INPUT)}, **weights})
    return net.eval()
