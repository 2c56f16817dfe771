"""The entity-aware reward R = R_terminal + R_checkpoint + R_discomfort, vectorised over the look-ahead's
actions. Each term, its source and where it follows EB-CADRL's code: ``docs/simulator.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from enum import IntEnum
from functools import cached_property

import numba
import numpy as np

from hmp.sim.entities import EntityType
from pipeline.base.tables import InvalidSetting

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
    time_bonus: bool = True
    """R_time is paid with R_success (the paper's and EB-CADRL's); ``false``: R_success alone, as CrowdNav's
    SARL reward (success 1, collision −0.25, discomfort (d − 0.2)·0.5·Δt, timeout 0)."""
    proximity: bool = True
    """R_prox is paid on a timeout and a collision (the paper's and EB-CADRL's); ``false``: not at all, as
    CrowdNav's SARL reward."""
    time_max_s: float = 180.0
    """t_max: the episode's time limit (Eq. R_terminal's timeout) and where R_time reaches 0 (Eq. R_time);
    chosen, the paper gives no value: 3× the ~60 s an A* path of a 200 m map takes at 3 m/s."""
    time_pref_s: float | None = None
    """t_pref: R_time is 1 before it (Eq. R_time). Unset (chosen, the paper gives no value): the episode's
    length at v_pref (:attr:`time_pref_from`), at most t_max, so that driving it at full speed earns
    R_time = 1 on a 356 m path as on a 150 m one (a fixed 60 s paid 0.51 for the first)."""
    time_pref_from: str = "path"
    """The episode's length an unset t_pref is taken from: ``path``, its A* path (HMP-DRL's, which knows
    the path); ``goal``, the straight start–goal distance, for a policy that knows no global path (the
    faithful EB-CADRL: its reward may not hold the path either)."""

    def __post_init__(self) -> None:
        if self.time_max_s <= 0:
            raise InvalidSetting("time_max_s", f"{self.time_max_s} must be positive")
        for entity in EntityType:
            kind = entity.name.lower()
            if (penalty := getattr(self, f"collision_{kind}")) > 0:
                raise InvalidSetting(
                    f"collision_{kind}", f"{penalty} must not be positive: a collision is a penalty"
                )
            for name in (f"discomfort_{kind}_m", f"discomfort_factor_{kind}"):
                if getattr(self, name) < 0:
                    raise InvalidSetting(name, f"{getattr(self, name)} must not be negative")
        if self.success <= 0:
            raise InvalidSetting("success", f"{self.success} must be positive: reaching the goal is the task")
        if self.checkpoint < 0:
            raise InvalidSetting(
                "checkpoint", f"{self.checkpoint} must not be negative (0: no checkpoint reward)"
            )
        if self.time_pref_from not in ("path", "goal"):
            raise InvalidSetting("time_pref_from", f"{self.time_pref_from!r}: use 'path' or 'goal'")
        if self.time_pref_s is not None and not 0 <= self.time_pref_s < self.time_max_s:
            got = f"{self.time_pref_s}, {self.time_max_s}"
            raise InvalidSetting("time_pref_s", f"need 0 <= time_pref_s < time_max_s, got {got}")

    def time_pref_for(self, path_length_m: float, start_goal_m: float, v_pref_m_s: float) -> float:
        """t_pref of an episode whose A* path is ``path_length_m`` long and whose goal lies ``start_goal_m``
        from its start (see :attr:`time_pref_s`)."""
        if self.time_pref_s is not None:
            return self.time_pref_s
        length = path_length_m if self.time_pref_from == "path" else start_goal_m
        return min(length / v_pref_m_s, self.time_max_s)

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


SCORING = tuple(f.name for f in fields(RewardConfig) if f.name != "time_max_s")
"""The reward's terms that only score a step, all but t_max (which also ends the episode, so is the task's):
a greedy look-ahead picks its actions by them, so a saved network carries those it was trained with and
is evaluated with them (:mod:`hmp.learning.saved`)."""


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
    checkpoint_entered: np.ndarray | bool,
    *,
    goal_radius_m: float,
    start_goal_m: float,
    time_pref_s: float,
    dt_s: float,
) -> StepReward:
    """R(t) = R_terminal + R_checkpoint + R_discomfort for a step, and its outcome (Eqs. i*, R_time, R_prox,
    R_terminal, R_checkpoint, R_discomfort).

    ``gaps_m`` ``(..., 4)``: d(e_i, t), the per-type minimum gaps over [t − Δt, t], +inf where a type is
    absent; ``goal_distance_m``: ‖p_t − g‖; ``elapsed_s``: t; ``checkpoint_entered``: p_t lies inside an
    unvisited checkpoint. ``goal_radius_m`` is r, ``start_goal_m`` d_max (the episode's start–goal
    distance) and ``time_pref_s`` the episode's t_pref; t_max is ``config.time_max_s``. One compiled loop
    over the flattened leading axes (:func:`_step_rewards`): the env calls this for the step and for the 81
    candidates of the look-ahead.
    """
    gaps_m = np.asarray(gaps_m, dtype=float)
    shape = np.broadcast_shapes(gaps_m.shape[:-1], np.shape(goal_distance_m), np.shape(elapsed_s))
    shape = np.broadcast_shapes(shape, np.shape(checkpoint_entered))

    def flat(values: np.ndarray | float | bool, dtype: type) -> np.ndarray:
        return np.ascontiguousarray(np.broadcast_to(np.asarray(values, dtype=dtype), shape)).reshape(-1)

    reward, outcome, hit = _step_rewards(
        np.ascontiguousarray(np.broadcast_to(gaps_m, (*shape, len(EntityType)))).reshape(-1, len(EntityType)),
        flat(goal_distance_m, float),
        flat(elapsed_s, float),
        flat(checkpoint_entered, bool),
        config.collision_penalties,
        config.discomfort_distances_m,
        config.discomfort_factors,
        config.success,
        config.checkpoint,
        config.time_bonus,
        config.proximity,
        time_pref_s,
        config.time_max_s,
        start_goal_m,
        goal_radius_m,
        dt_s,
    )
    return StepReward(reward=reward.reshape(shape), outcome=outcome.reshape(shape), hit=hit.reshape(shape))


@numba.njit(cache=True)
def time_reward(t: float, t_pref: float, t_max: float) -> float:
    """Eq. R_time: 1 before t_pref, falling linearly to 0 at t_max, 0 after."""
    if t < t_pref:
        return 1.0
    if t <= t_max and t_max > t_pref:
        return (t_max - t) / (t_max - t_pref)
    return 0.0


@numba.njit(cache=True)
def _step_rewards(
    gaps: np.ndarray,
    goal_distance: np.ndarray,
    elapsed: np.ndarray,
    entered: np.ndarray,
    penalties: np.ndarray,
    discomfort_distances: np.ndarray,
    discomfort_factors: np.ndarray,
    success: float,
    checkpoint: float,
    time_bonus: bool,
    proximity: bool,
    t_pref: float,
    t_max: float,
    d_max: float,
    r: float,
    dt: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`step_reward` over flat arrays, the paper's cases in the paper's order."""
    n = len(goal_distance)
    reward = np.empty(n)
    outcome = np.empty(n, dtype=np.int8)
    hit = np.full(n, NO_HIT, dtype=np.int8)
    for i in range(n):
        closest = 0  # Eq. i*: the type of the overall closest entity (the first in A, B, C, O order on a tie)
        for kind in range(1, gaps.shape[1]):
            if gaps[i, kind] < gaps[i, closest]:
                closest = kind
        d_min = gaps[i, closest]
        prox = 1.0 - goal_distance[i] / d_max if proximity else 0.0  # Eq. R_prox
        total = checkpoint if entered[i] else 0.0  # Eq. R_checkpoint
        at_goal = goal_distance[i] <= r
        if elapsed[i] >= t_max and not at_goal:  # Eq. R_terminal, in its order: timeout,
            outcome[i] = TIMEOUT
            total += prox
        elif d_min <= 0:  # collision with the closest type,
            outcome[i], hit[i] = COLLISION, closest
            total += penalties[closest] + prox
        elif at_goal:  # success,
            outcome[i] = SUCCESS
            total += success + (time_reward(elapsed[i], t_pref, t_max) if time_bonus else 0.0)
        else:  # or nothing
            outcome[i] = NOTHING
        if 0 < d_min < discomfort_distances[closest]:  # Eq. R_discomfort, on every step but a collision's
            total += (d_min - discomfort_distances[closest]) * discomfort_factors[closest] * dt
        reward[i] = total
    return reward, outcome, hit


NOTHING, SUCCESS, COLLISION, TIMEOUT = (int(o) for o in Outcome)
