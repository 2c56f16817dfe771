"""The entity-aware reward R = R_terminal + R_checkpoint + R_discomfort, vectorised over the look-ahead's
actions. Each term, its source and where it follows EB-CADRL's code: ``docs/simulator.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from functools import cached_property

import numba
import numpy as np

from hmp.sim.entities import EntityType
from pipeline.jobs.tables import InvalidSetting

NO_HIT = -1
"""``hit`` where no entity was hit."""


class Outcome(IntEnum):
    """How a step ended."""

    NOTHING = 0
    SUCCESS = 1
    COLLISION = 2
    TIMEOUT = 3


@dataclass(frozen=True)
class RewardConfig:
    """Reward constants; the paper's values where it gives them, else ours (marked "chosen")."""

    success: float = 3.0
    """R_success: paid with R_time on reaching the goal (R_terminal)."""
    checkpoint: float = 0.3
    """R_cp: paid once per checkpoint reached (R_checkpoint)."""
    collision_adult: float = -1.5
    """R_coll(A) (R_terminal, collision)."""
    collision_bicycle: float = -2.0
    """R_coll(B) (R_terminal, collision)."""
    collision_child: float = -2.5
    """R_coll(C) (R_terminal, collision)."""
    collision_obstacle: float = -1.0
    """R_coll(O) (R_terminal, collision)."""
    discomfort_adult_m: float = 0.1
    """d_disc(A) (R_discomfort)."""
    discomfort_bicycle_m: float = 0.2
    """d_disc(B) (R_discomfort)."""
    discomfort_child_m: float = 0.2
    """d_disc(C) (R_discomfort)."""
    discomfort_obstacle_m: float = 0.0
    """d_disc(O) (R_discomfort); chosen: the paper's factor for O is 0, so it has no effect by default."""
    discomfort_factor_adult: float = 0.5
    """p_disc(A) (R_discomfort)."""
    discomfort_factor_bicycle: float = 1.0
    """p_disc(B) (R_discomfort)."""
    discomfort_factor_child: float = 1.0
    """p_disc(C) (R_discomfort)."""
    discomfort_factor_obstacle: float = 0.0
    """p_disc(O) (R_discomfort)."""
    time_good_s: float = 60.0
    """R_time is 1 up to here; chosen: ~the fastest crossing of a 150–200 m path at 3 m/s."""
    time_max_s: float = 180.0
    """R_time reaches 0 here; chosen: the robot's time limit, as EB-CADRL (time_max = time_limit)."""
    prox_distance_m: float = 200.0 * math.sqrt(2.0)
    """R_prox = 1 − d_goal / this; chosen: a 200 m map's diagonal, the farthest a goal can be, so R_prox
    stays in [0, 1] as with EB-CADRL's 10 m on its 9 m room."""

    def __post_init__(self) -> None:
        if not 0 <= self.time_good_s < self.time_max_s:
            got = f"{self.time_good_s}, {self.time_max_s}"
            raise InvalidSetting("time_good_s", f"need 0 <= time_good_s < time_max_s, got {got}")
        if self.prox_distance_m <= 0:
            raise InvalidSetting("prox_distance_m", f"{self.prox_distance_m} must be positive")

    def _by_type(self, prefix: str, suffix: str = "") -> np.ndarray:
        return np.array([getattr(self, f"{prefix}_{e.name.lower()}{suffix}") for e in EntityType])

    @cached_property  # read on every step: built once per config
    def collision_penalties(self) -> np.ndarray:
        """``(4,)`` R_coll indexed by :class:`EntityType`."""
        return self._by_type("collision")

    @cached_property  # read on every step: built once per config
    def discomfort_distances_m(self) -> np.ndarray:
        """``(4,)`` d_disc indexed by :class:`EntityType`."""
        return self._by_type("discomfort", "_m")

    @cached_property  # read on every step: built once per config
    def discomfort_factors(self) -> np.ndarray:
        """``(4,)`` p_disc indexed by :class:`EntityType`."""
        return self._by_type("discomfort_factor")


@dataclass(frozen=True)
class StepReward:
    """A step's reward and how it ended, as arrays over the caller's leading axes."""

    reward: np.ndarray
    outcome: np.ndarray
    """:class:`Outcome` values."""
    hit: np.ndarray
    """The :class:`EntityType` hit on a collision, else :data:`NO_HIT`."""

    @property
    def done(self) -> np.ndarray:
        return np.asarray(self.outcome != Outcome.NOTHING)


def step_reward(
    config: RewardConfig,
    gaps_m: np.ndarray,
    goal_distance_m: np.ndarray | float,
    elapsed_s: np.ndarray | float,
    checkpoints_reached: np.ndarray | int,
    *,
    goal_radius_m: float,
    time_limit_s: float,
    dt_s: float,
) -> StepReward:
    """R = R_terminal + R_checkpoint + R_discomfort for a step, and its outcome.

    ``gaps_m`` ``(..., 4)``: per-type minimum gaps over the step; ``goal_distance_m``: robot centre to goal
    at t; ``elapsed_s``: episode time at t; ``checkpoints_reached``: checkpoints first reached on the step.
    Success is within ``goal_radius_m`` of the goal; timeout is ``elapsed_s >= time_limit_s``.
    One compiled loop (:func:`_step_rewards`) over the flattened leading axes: the env calls this twice
    per step, once for the 81 candidates, and a dozen numpy calls cost more than the arithmetic.
    """
    gaps_m = np.asarray(gaps_m, dtype=float)
    shape = np.broadcast_shapes(gaps_m.shape[:-1], np.shape(goal_distance_m), np.shape(elapsed_s))
    shape = np.broadcast_shapes(shape, np.shape(checkpoints_reached))

    def flat(values: np.ndarray | float, dtype: type) -> np.ndarray:
        return np.ascontiguousarray(np.broadcast_to(np.asarray(values, dtype=dtype), shape)).reshape(-1)

    reward, outcome, hit = _step_rewards(
        np.ascontiguousarray(np.broadcast_to(gaps_m, (*shape, len(EntityType)))).reshape(-1, len(EntityType)),
        flat(goal_distance_m, float),
        flat(elapsed_s, float),
        flat(checkpoints_reached, float),
        config.collision_penalties,
        config.discomfort_distances_m,
        config.discomfort_factors,
        config.success,
        config.checkpoint,
        config.time_good_s,
        config.time_max_s,
        config.prox_distance_m,
        goal_radius_m,
        time_limit_s,
        dt_s,
    )
    return StepReward(reward=reward.reshape(shape), outcome=outcome.reshape(shape), hit=hit.reshape(shape))


@numba.njit(cache=True)
def _step_rewards(
    gaps: np.ndarray,
    goal_distance: np.ndarray,
    elapsed: np.ndarray,
    reached: np.ndarray,
    penalties: np.ndarray,
    discomfort_distances: np.ndarray,
    discomfort_factors: np.ndarray,
    success: float,
    checkpoint: float,
    time_good: float,
    time_max: float,
    prox_distance: float,
    goal_radius: float,
    time_limit: float,
    dt: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`step_reward` over flat arrays: timeout, then collision, then success, else discomfort."""
    n = len(goal_distance)
    reward = np.empty(n)
    outcome = np.empty(n, dtype=np.int8)
    hit = np.full(n, NO_HIT, dtype=np.int8)
    for i in range(n):
        harshest, closest = -1, -1
        for kind in range(gaps.shape[1]):
            gap = gaps[i, kind]
            if gap < 0 and (harshest < 0 or penalties[kind] < penalties[harshest]):
                harshest = kind
            if gap < discomfort_distances[kind] and (closest < 0 or gap < gaps[i, closest]):
                closest = kind
        prox = 1.0 - goal_distance[i] / prox_distance
        total = checkpoint * reached[i]
        if elapsed[i] >= time_limit:
            outcome[i] = TIMEOUT
            total += prox
        elif harshest >= 0:
            outcome[i], hit[i] = COLLISION, harshest
            total += penalties[harshest] + prox
        elif goal_distance[i] < goal_radius:
            outcome[i] = SUCCESS
            total += success + min(max((time_max - elapsed[i]) / (time_max - time_good), 0.0), 1.0)
        else:
            outcome[i] = NOTHING
            if closest >= 0:
                total += (gaps[i, closest] - discomfort_distances[closest]) * discomfort_factors[closest] * dt
        reward[i] = total
    return reward, outcome, hit


NOTHING, SUCCESS, COLLISION, TIMEOUT = (int(o) for o in Outcome)
