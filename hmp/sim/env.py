"""The simulator as a Gymnasium environment: one dataset episode per reset, the robot-centric joint state
as observation, and the 81-action look-ahead that the value policy scores.

Observation layout, obstacle sensing and the look-ahead's rules: ``docs/simulator.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from hmp.errors import EnvError
from hmp.sim import checkpoints as cp
from hmp.sim.config import SimConfig
from hmp.sim.crowd import Crowd, CrowdConfig
from hmp.sim.entities import AGENT_TYPES, EntityType
from hmp.sim.geometry import ObstacleField, goal_angle, step_gaps, to_robot_frame, velocity_to_robot_frame
from hmp.sim.obstacles import StaticObstacles
from hmp.sim.reward import NO_HIT, Outcome, StepReward, step_reward
from hmp.sim.robot import RobotState, step, step_all
from pipeline.frozen.dataset import Dataset, EpisodeRecord, cell_to_metres

SELF_FEATURES = 6
"""``[d_g, v_pref, θ, r, v_x, v_y]``."""
ENTITY_FEATURES = 7 + len(EntityType)
"""``[p_x, p_y, v_x, v_y, r, d, r + r_robot]`` + one-hot type."""
OUTCOME_NAMES = {
    Outcome.NOTHING: None,
    Outcome.SUCCESS: "success",
    Outcome.COLLISION: "collision",
    Outcome.TIMEOUT: "timeout",
}
"""``info["outcome"]`` of each :class:`~hmp.sim.reward.Outcome`."""


class Lookahead(NamedTuple):
    """Every action's one-step outcome, as :meth:`CrowdNavEnv.lookahead` predicts it."""

    robot: np.ndarray
    """``(81, 6 + 4K)`` next self states (with checkpoint features)."""
    entities: np.ndarray
    """``(81, n, 11)`` next entity states, n = the rows in use now (no padding, no mask)."""
    reward: np.ndarray
    """``(81,)`` the step's reward."""
    done: np.ndarray
    """``(81,)`` bool: the step would end the episode (success, collision or timeout), so no value follows."""
    collision: np.ndarray
    """``(81,)`` bool: the step would end in a collision (with the crowd as predicted)."""
    scene: CandidateScene
    """What ``entities`` are made from, a 20th of their size: what imitation stores to rank the 81."""


class CandidateScene(NamedTuple):
    """One set of entities seen from 81 robot poses: the parts :func:`entity_rows` makes the look-ahead's
    entity states from. Every array may carry leading batch axes (a batch of stored look-aheads)."""

    positions: np.ndarray
    """``(n, 2)`` the entities' predicted map-frame positions: agents, then sensed obstacle cells."""
    velocities: np.ndarray
    """``(n, 2)``"""
    radii: np.ndarray
    """``(n,)``"""
    types: np.ndarray
    """``(n,)`` int8 :class:`~hmp.sim.entities.EntityType` values."""
    robot_position: np.ndarray
    """``(81, 2)`` each candidate's next robot position."""
    angle_rad: np.ndarray
    """``(81,)`` each candidate's robot-centric frame: the angle to the goal from its next position."""

    def entity_states(self, robot_radius_m: float) -> np.ndarray:
        """``(..., 81, n, 11)`` the entity states of every candidate."""
        positions, velocities = self.positions[..., None, :, :], self.velocities[..., None, :, :]
        radii, types = self.radii[..., None, :], self.types[..., None, :]
        return entity_rows(
            positions, velocities, radii, types, self.robot_position, self.angle_rad, robot_radius_m
        )


@dataclass(frozen=True)
class ObservationConfig:
    """How static obstacles are sensed as type-O entities."""

    sectors: int = 16
    """N: angular sectors around the robot, each giving at most one obstacle row."""
    sensing_range_m: float = 10.0
    """Obstacles farther than this from the robot's centre are not sensed."""

    def __post_init__(self) -> None:
        if self.sectors < 1 or self.sensing_range_m <= 0:
            raise ValueError(f"need at least one sector and a positive range, got {self}")


def max_agents(crowd: CrowdConfig) -> int:
    """The most agents alive at once: each spawn's agents live at most ``lifetime_steps``."""
    per_spawn = sum(crowd.per_spawn(kind) for kind in AGENT_TYPES)
    return per_spawn * math.ceil(crowd.lifetime_steps / crowd.spawn_period_steps)


def max_entities(config: SimConfig, observation: ObservationConfig) -> int:
    """Rows of the observation's entity table: every agent that can be alive plus one per sector."""
    return max_agents(config.crowd) + observation.sectors


def boundary_cells(occupied: np.ndarray, resolution_m: float) -> np.ndarray:
    """``(m, 2)`` map-frame centres of the occupied cells with a free 4-neighbour: what sensing can see."""
    occupied = np.asarray(occupied, dtype=bool)
    free = np.pad(~occupied, 1, constant_values=False)  # off the map is not free space to border
    borders = free[:-2, 1:-1] | free[2:, 1:-1] | free[1:-1, :-2] | free[1:-1, 2:]
    rows, cols = np.nonzero(occupied & borders)
    x, y = cell_to_metres(rows, cols, occupied.shape[0], resolution_m)
    return np.stack([x, y], axis=-1)


@dataclass(frozen=True)
class SensingCells:
    """Cells bucketed in horizontal strips, sorted by x within each, so a disc query reads a few slices."""

    xy: np.ndarray
    """``(m, 2)`` map-frame centres, ordered by (strip, x)."""
    strip_m: float
    starts: np.ndarray
    """``(strips + 1,)``: strip ``i`` holds ``xy[starts[i]:starts[i + 1]]``."""

    @classmethod
    def of(cls, xy: np.ndarray, strip_m: float) -> SensingCells:
        strip = np.floor(xy[:, 1] / strip_m).astype(np.int64) if len(xy) else np.zeros(0, np.int64)
        order = np.lexsort((xy[:, 0], strip))
        counts = np.bincount(strip, minlength=1)
        return cls(xy[order], strip_m, np.concatenate([[0], np.cumsum(counts)]))

    def near(self, position: np.ndarray, range_m: float) -> np.ndarray:
        """The cells within ``range_m`` of a point."""
        last = len(self.starts) - 2
        low, high = np.floor((position[1] + np.array([-range_m, range_m])) / self.strip_m).astype(int)
        pieces = []
        for strip in range(max(low, 0), min(high, last) + 1):
            row = self.xy[self.starts[strip] : self.starts[strip + 1]]
            a, b = np.searchsorted(row[:, 0], [position[0] - range_m, position[0] + range_m])
            pieces.append(row[a:b])
        window = np.concatenate(pieces) if pieces else np.empty((0, 2))
        return window[np.sum((window - position) ** 2, axis=-1) <= range_m * range_m]


def sector_obstacles(
    cells: SensingCells, position: np.ndarray, angle_rad: float, config: ObservationConfig
) -> np.ndarray:
    """Map-frame centres of the nearest cell in each sector within range, in sector order (empty left out)."""
    near = cells.near(position, config.sensing_range_m)
    rel = to_robot_frame(near, position, angle_rad)
    sector = np.floor(np.mod(np.arctan2(rel[:, 1], rel[:, 0]), 2 * np.pi) / (2 * np.pi / config.sectors))
    sector = np.minimum(sector.astype(np.int64), config.sectors - 1)  # mod may round up to exactly 2π
    order = np.lexsort((np.sum(rel * rel, axis=-1), sector))  # by sector, nearest first within each
    ordered = sector[order]
    first = np.concatenate([[True], ordered[1:] != ordered[:-1]]) if len(order) else np.zeros(0, bool)
    return near[order[first]]


def entity_rows(
    positions: np.ndarray,
    velocities: np.ndarray,
    radii: np.ndarray,
    types: np.ndarray,
    robot_position: np.ndarray,
    angle_rad: np.ndarray | float,
    robot_radius_m: float,
) -> np.ndarray:
    """``(..., n, 11)`` entity states in the robot-centric frame at ``robot_position`` (``(..., 2)``).

    Entities ``(n, ...)`` or ``(..., n, ...)`` broadcast against the leading robot axes (the look-ahead's
    81 candidates against one set of agents).
    """
    robot_position = np.asarray(robot_position, dtype=float)
    angle = np.asarray(angle_rad, dtype=float)[..., None]
    rel = to_robot_frame(positions, robot_position[..., None, :], angle)
    out = np.empty((*rel.shape[:-1], ENTITY_FEATURES))  # filled in place: no concatenation of 11 parts
    out[..., 0:2] = rel
    out[..., 2:4] = velocity_to_robot_frame(velocities, angle)
    out[..., 4] = radii
    out[..., 5] = np.sqrt(np.einsum("...i,...i->...", rel, rel))
    out[..., 6] = out[..., 4] + robot_radius_m
    out[..., 7:] = np.eye(len(EntityType))[types]
    return out


def wrap_angle(angle_rad: np.ndarray | float) -> np.ndarray:
    """An angle in [−π, π] (π itself only by rounding)."""
    return np.mod(np.asarray(angle_rad) + np.pi, 2 * np.pi) - np.pi


@dataclass(frozen=True)
class MapStatics:
    """What one map's static obstacles give the simulator, built once per map."""

    obstacles: StaticObstacles
    """RVO2 polygons, for the crowd."""
    field: ObstacleField
    """Clearance, for the robot's obstacle gaps."""
    cells: SensingCells
    """:func:`boundary_cells`, for sensing."""

    @classmethod
    def from_grid(cls, occupied: np.ndarray, resolution_m: float, sensing_range_m: float) -> MapStatics:
        return cls(
            StaticObstacles.from_grid(occupied, resolution_m),
            ObstacleField.from_grid(occupied, resolution_m),
            SensingCells.of(boundary_cells(occupied, resolution_m), sensing_range_m),
        )


class CrowdNavEnv(gym.Env):
    """Robot navigation through an ORCA crowd on one dataset map per episode (module docstring: spaces).

    ``reset(seed=..., options={"episode": id})`` starts an episode (drawn from ``split`` with the env's
    ``np_random`` when none is given); the crowd's generator is drawn from ``np_random`` too, so the same
    seed, episode and actions give the same observations and rewards. ``step`` past the end of an episode
    keeps simulating; call ``reset``.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - Gymnasium declares it so

    def __init__(
        self,
        dataset: Dataset,
        config: SimConfig = SimConfig(),  # noqa: B008 - frozen, so one shared default is safe
        split: str | None = None,
        observation: ObservationConfig = ObservationConfig(),
    ):
        self.dataset = dataset
        self.config = config
        self.split = split
        self.observation_config = observation
        self.dt_s = config.crowd.dt_s
        self.actions = config.robot.actions
        self.max_entities = max_entities(config, observation)
        self.action_space = spaces.Discrete(len(self.actions))
        k = config.checkpoints.k
        self.observation_space = spaces.Dict(
            {
                "robot": spaces.Box(-np.inf, np.inf, (SELF_FEATURES + cp.FEATURES * k,), np.float64),
                "entities": spaces.Box(-np.inf, np.inf, (self.max_entities, ENTITY_FEATURES), np.float64),
                "mask": spaces.MultiBinary(self.max_entities),
            }
        )
        self._statics: tuple[str, MapStatics] | None = None  # the current map's, rebuilt when it changes
        self.episode: EpisodeRecord | None = None

    # -- episode set-up ----------------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        episode_id = (options or {}).get("episode")
        if episode_id is None:
            ids = self.dataset.episode_ids(self.split)
            if not ids:
                raise EnvError(f"split {self.split!r} has no episodes to draw from")
            episode_id = ids[int(self.np_random.integers(len(ids)))]
        episode = self.dataset.episode(episode_id)
        self.episode = episode
        resolution = episode.map.resolution_m
        statics = self._static(episode)
        self.field, self.cells = statics.field, statics.cells
        self.half_cell_m = resolution / 2  # an obstacle row's radius: a cell as the clearance field counts it
        path_xy = cp.path_to_metres(episode.path, episode.map.occupied.shape[0], resolution)
        start, goal = path_xy[0], path_xy[-1]
        ahead = path_xy[1] if len(path_xy) > 1 else goal
        self.goal = goal
        self.checkpoints = cp.for_path(path_xy, self.config.checkpoints, self.config.robot.radius_m)
        self.visited = np.zeros(len(self.checkpoints), dtype=bool)
        """Algorithm 1's V: the checkpoints the robot has been inside."""
        self.last_checkpoint = -1
        """m = max{i : c_i ∈ V}."""
        self.start_goal_m = float(np.linalg.norm(goal - start))
        """d_max of Eq. R_prox: the start–goal distance."""
        v_pref = self.config.robot.v_pref_m_s
        self.time_pref_s = self.config.reward.time_pref_for(episode.path_length_m, self.start_goal_m, v_pref)
        """t_pref of Eq. R_time."""
        self.robot = RobotState(float(start[0]), float(start[1]), float(goal_angle(start, ahead)))
        self.steps = 0
        crowd_rng = np.random.default_rng(int(self.np_random.integers(2**63)))
        self.crowd = Crowd(self.config.crowd, statics.obstacles, crowd_rng)
        self.crowd.spawn(self.robot.position, goal)
        observation = self._observe()
        return observation, {"episode": episode_id, "elapsed_s": 0.0}

    def _static(self, episode: EpisodeRecord) -> MapStatics:
        """A map's static obstacles, built on its first episode only (the last map's are kept)."""
        key = episode.map.map_id
        if self._statics is None or self._statics[0] != key:
            self._statics = (
                key,
                MapStatics.from_grid(
                    episode.map.occupied, episode.map.resolution_m, self.observation_config.sensing_range_m
                ),
            )
        return self._statics[1]

    # -- one step ----------------------------------------------------------------------------------------

    def step(self, action: int) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if self.episode is None:
            raise EnvError("step() before reset(): reset the env to start an episode")
        if not self.action_space.contains(action):
            raise EnvError(f"action {action!r} is not an integer in 0..{len(self.actions) - 1}")
        cfg = self.config
        radius = cfg.robot.radius_m
        before = self.robot
        self.robot = step(before, self.actions, int(action), self.dt_s)
        start, end = before.position, self.robot.position
        self.crowd.step()  # the robot is invisible: the crowd moves without it
        # Gaps over [t − Δt, t] to every agent alive at t − Δt, one that left on the step included.
        move = self.crowd.last_move
        assert move is not None
        gaps = step_gaps(self.field, start, end, radius, move.before, move.after, move.radii, move.types)[0]
        visit = cp.visit(self.checkpoints, self.visited, end)
        self.visited, self.last_checkpoint = visit.visited, int(visit.last)
        self.steps += 1
        result = self._reward(gaps, end, self.steps * self.dt_s, visit.entered)
        if self.crowd.spawn_due:
            self.crowd.spawn(end, self.goal)
        outcome = Outcome(int(result.outcome))
        info = {
            "outcome": OUTCOME_NAMES[outcome],
            "hit": None if int(result.hit) == NO_HIT else EntityType(int(result.hit)).letter,
            "elapsed_s": self.steps * self.dt_s,
            "checkpoint_entered": bool(visit.entered),
            "last_checkpoint": int(self.last_checkpoint),
            "min_gaps_m": {kind.letter: float(gaps[kind]) for kind in EntityType},
        }
        terminated = outcome in (Outcome.SUCCESS, Outcome.COLLISION)
        return self._observe(), float(result.reward), terminated, outcome == Outcome.TIMEOUT, info

    def _reward(
        self, gaps: np.ndarray, position: np.ndarray, elapsed_s: float, entered: np.ndarray
    ) -> StepReward:
        return step_reward(
            self.config.reward,
            gaps,
            np.linalg.norm(np.asarray(position) - self.goal, axis=-1),
            elapsed_s,
            entered,
            goal_radius_m=self.config.robot.radius_m,
            start_goal_m=self.start_goal_m,
            time_pref_s=self.time_pref_s,
            dt_s=self.dt_s,
        )

    # -- observation -------------------------------------------------------------------------------------

    def robot_features(
        self,
        position: np.ndarray,
        velocity: np.ndarray,
        heading_rad: np.ndarray | float,
        last: np.ndarray | int,
    ) -> np.ndarray:
        """``(..., 6 + 4K)`` self state and checkpoint features, robot-centric; broadcasts over candidates."""
        cfg = self.config
        position = np.asarray(position, dtype=float)
        angle = goal_angle(position, self.goal)
        d_goal = np.linalg.norm(self.goal - position, axis=-1)
        vel = velocity_to_robot_frame(velocity, angle)
        theta = wrap_angle(np.asarray(heading_rad) - angle)
        lead = np.broadcast_to(d_goal, theta.shape)
        self_state = np.stack(
            [
                lead,
                np.full(theta.shape, cfg.robot.v_pref_m_s),
                theta,
                np.full(theta.shape, cfg.robot.radius_m),
                vel[..., 0],
                vel[..., 1],
            ],
            axis=-1,
        )
        selected = cp.select(self.checkpoints, last, position, cfg.checkpoints)
        centres, radii = cp.targets(
            self.checkpoints, selected, position, cfg.checkpoints, self.field, cfg.robot.radius_m
        )
        features = cp.features(self.goal, centres, radii, position).reshape(*theta.shape, -1)
        return np.concatenate([self_state, features], axis=-1)

    def _observe(self) -> dict[str, np.ndarray]:
        robot = self.robot
        position = robot.position
        angle = float(goal_angle(position, self.goal))
        self.sensed = sector_obstacles(self.cells, position, angle, self.observation_config)
        rows = entity_rows(
            *self._entities(self.crowd.positions, self.crowd.velocities),
            position,
            angle,
            self.config.robot.radius_m,
        )
        if len(rows) > self.max_entities:
            raise EnvError(f"{len(rows)} entities exceed the observation's {self.max_entities} rows")
        entities = np.zeros((self.max_entities, ENTITY_FEATURES))
        entities[: len(rows)] = rows
        mask = np.zeros(self.max_entities, dtype=np.int8)
        mask[: len(rows)] = 1
        features = self.robot_features(position, robot.velocity, robot.heading_rad, self.last_checkpoint)
        return {"robot": features, "entities": entities, "mask": mask}

    def _entities(
        self, agent_positions: np.ndarray, agent_velocities: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Agents then sensed obstacle cells as parallel arrays: positions, velocities, radii, types."""
        n_obstacles = len(self.sensed)
        return (
            np.concatenate([agent_positions, self.sensed]),
            np.concatenate([agent_velocities, np.zeros((n_obstacles, 2))]),
            np.concatenate([self.crowd.radii, np.full(n_obstacles, self.half_cell_m)]),
            np.concatenate([self.crowd.types, np.full(n_obstacles, EntityType.OBSTACLE, dtype=np.int8)]),
        )

    # -- look-ahead --------------------------------------------------------------------------------------

    def predicted_agents(self) -> np.ndarray:
        """``(n, 2)`` the agents' positions at t + Δt at constant velocity: one prediction for all actions."""
        return self.crowd.positions + self.crowd.velocities * self.dt_s

    def candidate_gaps(self, ends: np.ndarray) -> np.ndarray:
        """``(A, 4)`` per-type minimum gaps of robot steps to ``ends`` ``(A, 2)``, agents predicted."""
        crowd = self.crowd
        return step_gaps(
            self.field,
            self.robot.position,
            ends,
            self.config.robot.radius_m,
            crowd.positions,
            self.predicted_agents(),
            crowd.radii,
            crowd.types,
        )

    def lookahead(self) -> Lookahead:
        """The next joint state, reward and end of every action (:class:`Lookahead`).

        ``n`` = living agents + sensed obstacle rows (the unpadded rows of the current observation). Agents
        are predicted once at constant velocity; the robot's 81 next states come from one
        :func:`hmp.sim.robot.step_all`. Like any one-step model it does not know of agents that leave or are
        spawned on the step (:meth:`step` drops leavers from the gaps and adds the newcomers after it).
        """
        radius = self.config.robot.radius_m
        nxt = step_all(self.robot, self.actions, self.dt_s)
        velocities = self.crowd.velocities
        agents_next = self.predicted_agents()
        gaps = self.candidate_gaps(nxt.position)
        visit = cp.visit(self.checkpoints, self.visited, nxt.position)
        result = self._reward(gaps, nxt.position, (self.steps + 1) * self.dt_s, visit.entered)
        robot_states = self.robot_features(nxt.position, nxt.velocity, nxt.heading_rad, visit.last)
        scene = CandidateScene(*self._entities(agents_next, velocities), nxt.position,
                               goal_angle(nxt.position, self.goal))  # fmt: skip
        collision = result.outcome == Outcome.COLLISION
        return Lookahead(
            robot_states, scene.entity_states(radius), result.reward, result.done, collision, scene
        )
