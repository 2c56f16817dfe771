"""The robot: a unicycle with the paper's 81 discrete actions, stepped one action or all 81 at once.

An action is a (speed, rotation) pair: the robot first turns by ``rotation`` (relative to its current
heading), then drives ``speed * dt`` along the new heading, as CrowdNav's ``ActionRot`` does. Index 0 is
stop; indices ``1 + i * rotation_samples + j`` hold speed ``i`` (slowest first) and rotation
``2π j / rotation_samples``.

The look-ahead scores every action from one state; :func:`step_all` gives the 81 next states in one
numpy call instead of 81 Python steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from pipeline.base.tables import InvalidSetting


@dataclass(frozen=True)
class RobotConfig:
    """The robot's settings.

    Defaults are chosen, not the paper's (it does not state them): maps are 200 m wide and start–goal
    pairs at least 150 m apart, so A* paths run ~160–300 m; the paper's mean time to goal of ~72 s then
    needs a cruise speed near 3 m/s (a delivery robot's pace on a pavement), and a 180 s limit leaves
    room for detours around the crowd. The radius is EB-CADRL's robot (0.3 m).
    """

    radius_m: float = 0.3
    """Disc radius; also the goal tolerance (success when within it of the goal)."""
    v_pref_m_s: float = 3.0
    """Preferred (and top) speed."""
    speed_samples: int = 5
    """Non-zero speeds, exponentially spaced in (0, v_pref] as CrowdNav."""
    rotation_samples: int = 16
    """Headings, uniform in [0, 2π) relative to the current heading."""

    def __post_init__(self) -> None:
        for name in ("radius_m", "v_pref_m_s"):
            if getattr(self, name) <= 0:
                raise InvalidSetting(name, f"{getattr(self, name)} must be positive")
        for name in ("speed_samples", "rotation_samples"):
            if getattr(self, name) < 1:
                raise InvalidSetting(name, f"{getattr(self, name)} must be at least 1")

    @cached_property
    def actions(self) -> ActionSet:
        """The discrete action set these settings define."""
        return action_set(self)


@dataclass(frozen=True)
class ActionSet:
    """The discrete actions as two parallel arrays; index 0 is stop."""

    speed_m_s: np.ndarray
    """``(n,)`` forward speed of each action."""
    rotation_rad: np.ndarray
    """``(n,)`` turn relative to the current heading, applied before driving."""

    def __len__(self) -> int:
        return len(self.speed_m_s)


def action_set(config: RobotConfig) -> ActionSet:
    """Stop plus speeds (e^{i/n} − 1)/(e − 1)·v_pref, i = 1..n, times headings 2πj/m (CrowdNav's set)."""
    i = np.arange(1, config.speed_samples + 1)
    speeds = (np.exp(i / config.speed_samples) - 1) / (math.e - 1) * config.v_pref_m_s
    rotations = np.arange(config.rotation_samples) * (2 * np.pi / config.rotation_samples)
    speed_grid, rotation_grid = np.meshgrid(speeds, rotations, indexing="ij")
    return ActionSet(
        speed_m_s=np.concatenate([[0.0], speed_grid.ravel()]),
        rotation_rad=np.concatenate([[0.0], rotation_grid.ravel()]),
    )


@dataclass(frozen=True)
class RobotState:
    """Where the robot is and how it moves, in the map frame (x east, y north, heading from +x)."""

    x_m: float
    y_m: float
    heading_rad: float
    vx_m_s: float = 0.0
    vy_m_s: float = 0.0

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x_m, self.y_m])

    @property
    def velocity(self) -> np.ndarray:
        return np.array([self.vx_m_s, self.vy_m_s])


@dataclass(frozen=True)
class NextStates:
    """The states after Δt of one or many actions, as arrays (leading axes are the actions')."""

    position: np.ndarray
    """``(..., 2)`` metres."""
    velocity: np.ndarray
    """``(..., 2)`` m/s, along the new heading."""
    heading_rad: np.ndarray
    """``(...)`` wrapped to [0, 2π)."""


def unicycle_step(
    state: RobotState, speed_m_s: np.ndarray | float, rotation_rad: np.ndarray | float, dt_s: float
) -> NextStates:
    """Turn by ``rotation``, then drive ``speed · dt`` straight; vectorised over the action arrays."""
    heading = np.mod(state.heading_rad + np.asarray(rotation_rad, dtype=float), 2 * np.pi)
    heading = np.where(heading >= 2 * np.pi, 0.0, heading)  # np.mod of a tiny negative rounds up to 2π
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    velocity = np.asarray(speed_m_s, dtype=float)[..., None] * direction
    return NextStates(position=state.position + velocity * dt_s, velocity=velocity, heading_rad=heading)


def step_all(state: RobotState, actions: ActionSet, dt_s: float) -> NextStates:
    """The next state of every action at once (``(n, 2)`` positions...), for the look-ahead."""
    return unicycle_step(state, actions.speed_m_s, actions.rotation_rad, dt_s)


def step(state: RobotState, actions: ActionSet, action: int, dt_s: float) -> RobotState:
    """The robot's state after taking one action for Δt."""
    nxt = unicycle_step(state, actions.speed_m_s[action], actions.rotation_rad[action], dt_s)
    (x, y), (vx, vy) = nxt.position, nxt.velocity
    return RobotState(float(x), float(y), float(nxt.heading_rad), float(vx), float(vy))
