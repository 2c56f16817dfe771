"""The crowd: adults, bicycles and children driven by ORCA (RVO2), spawned ahead of the robot, blind to it.

Why slots are parked instead of removed, and why RVO2 holds only a window of obstacles: ``docs/simulator.md``.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, fields

import numpy as np
import pyrvo

from hmp.sim.entities import AGENT_TYPES, EntityType
from hmp.sim.geometry import from_robot_frame, goal_angle
from hmp.sim.obstacles import StaticObstacles, rvo_rings
from pipeline.jobs.tables import InvalidSetting


@dataclass(frozen=True)
class CrowdConfig:
    """The crowd's settings; defaults follow the paper where it gives them (Δt, spawning).

    Speed and radius ranges (m/s, m) are chosen for a street, since the paper does not state them: a
    ~72 s time to goal over paths >= 150 m puts the robot near 3 m/s, far above EB-CADRL's indoor
    crowd. Adults walk at 0.8-1.8 m/s (pedestrian studies give ~1.3 m/s on average), children at
    0.5-1.6 m/s, bicycles ride at 1.4-4.0 m/s (a cyclist slowed by a crowd up to ~15 km/h on a shared
    pavement). Radii are body half-widths plus a margin: children 0.15-0.40 m, adults 0.25-0.45 m,
    bicycles 0.35-0.70 m (a bicycle is ~1.8 m long). Each pair of types overlaps in both speed and
    radius, and all three in speed 1.5-1.6 m/s with radius 0.35-0.40 m, so that type cannot be read
    from size and speed alone, as in EB-CADRL.
    """

    dt_s: float = 0.25
    """Simulation time step (the paper's Δt)."""
    adult_speed_m_s: tuple[float, ...] = (0.8, 1.8)
    """Uniform range of an adult's preferred (and top) speed."""
    adult_radius_m: tuple[float, ...] = (0.25, 0.45)
    """Uniform range of an adult's radius."""
    bicycle_speed_m_s: tuple[float, ...] = (1.4, 4.0)
    """Uniform range of a bicycle's preferred (and top) speed."""
    bicycle_radius_m: tuple[float, ...] = (0.35, 0.70)
    """Uniform range of a bicycle's radius."""
    child_speed_m_s: tuple[float, ...] = (0.5, 1.6)
    """Uniform range of a child's preferred (and top) speed."""
    child_radius_m: tuple[float, ...] = (0.15, 0.40)
    """Uniform range of a child's radius."""
    adults_per_spawn: int = 4
    """Adults added at t = 0 and at each spawn (paper: 4; its second scenario 1)."""
    bicycles_per_spawn: int = 4
    """Bicycles added at t = 0 and at each spawn (paper: 4; its second scenario 1)."""
    children_per_spawn: int = 4
    """Children added at t = 0 and at each spawn (paper: 4; its second scenario 1)."""
    spawn_period_steps: int = 80
    """Steps between spawns (paper: 80, i.e. 20 s)."""
    lifetime_steps: int = 80
    """Steps an agent lives before it leaves the scene (paper: 80)."""
    spawn_square_m: float = 40.0
    """Side of the square whose opposite edges hold each new agent's start and goal (paper: 40 m)."""
    spawn_tries: int = 64
    """Candidate placements per new agent before it is skipped, so spawning never hangs."""
    spawn_gap_m: float = 0.3
    """Free space kept at spawn between a new agent and other agents or obstacles, beyond the radii."""
    spawn_robot_gap_m: float = 2.0
    """Distance kept at spawn between the robot's centre and a new agent's disc."""
    neighbour_distance_m: float = 10.0
    """ORCA: how far an agent looks for other agents (CrowdNav: 10 m)."""
    max_neighbours: int = 10
    """ORCA: how many nearby agents it considers (CrowdNav: 10)."""
    time_horizon_s: float = 5.0
    """ORCA: how far ahead it avoids other agents (CrowdNav: 5 s)."""
    obstacle_time_horizon_s: float = 2.0
    """ORCA: how far ahead it avoids obstacles; short, so agents do not crawl along facades."""
    obstacle_margin_m: float = 10.0
    """RVO2 holds the obstacles within this of the spawn square and the living agents, not the whole map."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, tuple) and not (len(value) == 2 and 0 < value[0] <= value[1]):
                raise InvalidSetting(f.name, f"{value!r}: must be a range (low, high) with 0 < low <= high")
            if isinstance(value, int) and value < (0 if f.name.endswith("_per_spawn") else 1):
                raise InvalidSetting(f.name, f"{value}: must be at least 1 (a count per spawn at least 0)")
            if isinstance(value, float) and value <= 0:
                raise InvalidSetting(f.name, f"{value}: must be positive")

    def speed_range(self, kind: EntityType) -> tuple[float, ...]:
        """The preferred-speed range of an agent type."""
        return getattr(self, f"{_FIELDS[kind][0]}_speed_m_s")

    def radius_range(self, kind: EntityType) -> tuple[float, ...]:
        """The radius range of an agent type."""
        return getattr(self, f"{_FIELDS[kind][0]}_radius_m")

    def per_spawn(self, kind: EntityType) -> int:
        """How many agents of a type each spawn adds."""
        return getattr(self, f"{_FIELDS[kind][1]}_per_spawn")


_FIELDS = {
    EntityType.ADULT: ("adult", "adults"),
    EntityType.BICYCLE: ("bicycle", "bicycles"),
    EntityType.CHILD: ("child", "children"),
}
"""Each agent type's prefix in :class:`CrowdConfig`'s field names: singular for ranges, plural for counts."""


_AT_REST = np.zeros(2)


class Crowd:
    """The living agents of one episode, stepped by ORCA; deterministic given ``rng``.

    Each step, call :meth:`spawn` when :attr:`spawn_due` (t = 0 and every ``spawn_period_steps``), then
    :meth:`step`. Arrays are read-only and replaced, not mutated, by each step and spawn, so a reference
    kept from an earlier step still holds that step's state.
    """

    def __init__(self, config: CrowdConfig, obstacles: StaticObstacles, rng: np.random.Generator):
        self.config = config
        self.obstacles = obstacles
        self._rng = rng
        self._sim = pyrvo.RVOSimulator()  # replaced, with the obstacles around the crowd, at each spawn
        self._window: tuple[float, ...] = (np.inf, np.inf, -np.inf, -np.inf)  # (west, south, east, north)
        self._near = obstacles
        self.steps = 0
        """Steps taken since t = 0."""
        self.placed = dict.fromkeys(AGENT_TYPES, 0)
        """Agents placed so far, per type."""
        self.skipped = dict.fromkeys(AGENT_TYPES, 0)
        """Agents that could not be placed in ``spawn_tries`` tries, per type."""
        self._spawned_at = -1
        self._next_id = 0
        self._free_slots: list[int] = []  # parked RVO2 agents, reused smallest first
        self._arrays: dict[str, np.ndarray] = {}
        self._set(
            position=np.empty((0, 2)),
            velocity=np.empty((0, 2)),
            goal=np.empty((0, 2)),
            radius=np.empty(0),
            speed=np.empty(0),
            kind=np.empty(0, dtype=np.int8),
            age=np.empty(0, dtype=np.int64),
            id=np.empty(0, dtype=np.int64),
            slot=np.empty(0, dtype=np.int64),
        )

    # Read-only views of the living agents, in a stable order (oldest first).
    @property
    def positions(self) -> np.ndarray:
        """``(n, 2)`` centres in the map frame (m)."""
        return self._arrays["position"]

    @property
    def velocities(self) -> np.ndarray:
        """``(n, 2)`` velocities over the last step (m/s)."""
        return self._arrays["velocity"]

    @property
    def goals(self) -> np.ndarray:
        """``(n, 2)`` goals in the map frame (m)."""
        return self._arrays["goal"]

    @property
    def radii(self) -> np.ndarray:
        """``(n,)`` radii (m)."""
        return self._arrays["radius"]

    @property
    def preferred_speeds(self) -> np.ndarray:
        """``(n,)`` preferred speeds (m/s), also ORCA's top speed."""
        return self._arrays["speed"]

    @property
    def types(self) -> np.ndarray:
        """``(n,)`` int8 :class:`~hmp.sim.entities.EntityType` values (the one-hot index)."""
        return self._arrays["kind"]

    @property
    def ages(self) -> np.ndarray:
        """``(n,)`` steps each agent has lived."""
        return self._arrays["age"]

    @property
    def ids(self) -> np.ndarray:
        """``(n,)`` ids, ascending and unique within the episode: they follow an agent as others leave."""
        return self._arrays["id"]

    def __len__(self) -> int:
        return len(self._arrays["id"])

    @property
    def spawn_due(self) -> bool:
        """Whether this step is a spawn step (t = 0 and every period) that has not spawned yet."""
        return self.steps % self.config.spawn_period_steps == 0 and self._spawned_at != self.steps

    def spawn(self, robot_position: np.ndarray, robot_goal: np.ndarray) -> int:
        """Add each type's agents per spawn in the square ahead of the robot; return how many were placed.

        The square's centre lies half its side ahead of the robot along the robot-to-goal direction and
        its axes follow that direction. Each agent starts on one edge and aims at a point on the opposite
        edge (edge pair, side and points uniform). Candidates are drawn ``spawn_tries`` at a time and the
        first whose start keeps clear of the robot, the agents and the obstacles, and whose goal is free,
        is kept; an agent without one is skipped and counted in :attr:`skipped`. If the square leaves the
        window of obstacles RVO2 holds, the window moves first (:meth:`_cover`).
        """
        cfg = self.config
        robot = np.asarray(robot_position, dtype=float)
        target = np.asarray(robot_goal, dtype=float)
        angle = float(goal_angle(robot, target)) if np.any(target != robot) else 0.0
        half = cfg.spawn_square_m / 2
        centre = robot + half * np.array([np.cos(angle), np.sin(angle)])
        kinds = np.array([k for k in AGENT_TYPES for _ in range(cfg.per_spawn(k))], dtype=np.int8)
        n, tries = len(kinds), cfg.spawn_tries
        low_r, high_r = np.array([cfg.radius_range(EntityType(k)) for k in kinds]).reshape(-1, 2).T
        low_v, high_v = np.array([cfg.speed_range(EntityType(k)) for k in kinds]).reshape(-1, 2).T
        radius = self._rng.uniform(low_r, high_r)
        speed = self._rng.uniform(low_v, high_v)
        start, goal = _edge_pairs(self._rng, (n, tries), half)
        start = from_robot_frame(start, centre, angle)
        goal = from_robot_frame(goal, centre, angle)
        corners = from_robot_frame(
            np.array([[-half, -half], [half, -half], [half, half], [-half, half]]), centre, angle
        )
        self._cover(np.concatenate([corners, self.positions, self.goals]))
        # Checks against what exists before this spawn, for all candidates at once, the costly one last.
        radii = np.broadcast_to(radius[:, None], (n, tries))
        need = radii + cfg.spawn_gap_m
        ok = np.linalg.norm(start - robot, axis=-1) >= radii + cfg.spawn_robot_gap_m
        ok &= _clear_of(start, need, self.positions, self.radii)
        room = self._near.room_m  # within the window: the same as the whole map's up to its margin
        ok[ok] = (room(start[ok]) >= need[ok]) & (room(goal[ok]) >= radii[ok])
        placed: list[int] = []
        picks: list[int] = []
        for i in range(n):  # new agents must also clear each other: one short loop over them
            candidates = ok[i] & _clear_of(start[i], need[i], start[placed, picks], radius[placed])
            if not candidates.any():
                self.skipped[EntityType(kinds[i])] += 1
                continue
            placed.append(i)
            picks.append(int(np.argmax(candidates)))  # the first good try
            self.placed[EntityType(kinds[i])] += 1
        count = len(placed)
        start, goal = start[placed, picks], goal[placed, picks]
        slots = [self._take_slot(start[j], radius[i], speed[i]) for j, i in enumerate(placed)]
        self._append(
            position=start,
            velocity=np.zeros((count, 2)),
            goal=goal,
            radius=radius[placed],
            speed=speed[placed],
            kind=kinds[placed],
            age=np.zeros(count, dtype=np.int64),
            id=self._next_id + np.arange(count, dtype=np.int64),
            slot=np.array(slots, dtype=np.int64),
        )
        self._next_id += count
        self._spawned_at = self.steps
        return count

    def step(self) -> None:
        """Advance Δt: every agent heads for its goal at its preferred speed and ORCA resolves conflicts;
        agents that reach their goal (within their radius) or reach their lifetime leave."""
        self.steps += 1
        if len(self) == 0:
            return
        sim, cfg, slots = self._sim, self.config, self._arrays["slot"].tolist()
        to_goal = self.goals - self.positions
        distance = np.linalg.norm(to_goal, axis=1)
        # Preferred velocity: straight to the goal at the preferred speed, slower for the last stretch.
        scale = np.minimum(self.preferred_speeds, distance / cfg.dt_s) / np.maximum(distance, 1e-9)
        for slot, v in zip(slots, (to_goal * scale[:, None]).tolist(), strict=True):
            sim.set_agent_pref_velocity(slot, v)
        sim.do_step()
        position = np.array([sim.get_agent_position(slot).to_tuple() for slot in slots])
        velocity = np.array([sim.get_agent_velocity(slot).to_tuple() for slot in slots])
        age = self.ages + 1
        arrived = np.linalg.norm(self.goals - position, axis=1) <= self.radii
        self._arrays = {**self._arrays, "position": position, "velocity": velocity, "age": age}
        leaving = arrived | (age >= cfg.lifetime_steps)
        if leaving.any():
            for slot in self._arrays["slot"][leaving].tolist():
                self._park(slot)
            self._set(**{name: array[~leaving] for name, array in self._arrays.items()})
        self._freeze()

    def _cover(self, points: np.ndarray) -> None:
        """Make RVO2 hold the obstacles around ``points`` (the spawn square, the agents and their goals).

        When the window must move, a new simulator takes the clipped obstacles and the living agents, in
        order; RVO2 cannot drop obstacles, and its processing is what makes the window pay.
        """
        margin = self.config.obstacle_margin_m
        low, high = points.min(axis=0) - margin, points.max(axis=0) + margin
        west, south, east, north = self._window
        if west <= low[0] and south <= low[1] and high[0] <= east and high[1] <= north:
            return
        self._window = (float(low[0]), float(low[1]), float(high[0]), float(high[1]))
        self._near = self.obstacles.clip(self._window)
        self._sim = pyrvo.RVOSimulator()
        self._sim.set_time_step(self.config.dt_s)
        for ring in rvo_rings(list(self._near.polygons)):
            self._sim.add_obstacle(ring.tolist())
        self._sim.process_obstacles()  # the obstacle kd-tree: once per window, never per step
        self._free_slots = []
        columns = (self.positions, self.radii, self.preferred_speeds, self.velocities)
        slots = [self._take_slot(*agent) for agent in zip(*columns, strict=True)]
        self._set(**{**self._arrays, "slot": np.array(slots, dtype=np.int64)})

    def _take_slot(
        self, position: np.ndarray, radius: float, speed: float, velocity: np.ndarray = _AT_REST
    ) -> int:
        """An RVO2 agent for a new agent: a parked one, else a new one."""
        cfg, sim = self.config, self._sim
        if not self._free_slots:
            return add_rvo_agent(sim, cfg, position, radius, speed, velocity)
        slot = heapq.heappop(self._free_slots)
        if not 0 <= slot < sim.get_num_agents():  # an out-of-range index would crash the process
            raise RuntimeError(f"RVO2 agent {slot} does not exist; it holds {sim.get_num_agents()}")
        sim.set_agent_position(slot, position.tolist())
        sim.set_agent_velocity(slot, velocity.tolist())
        sim.set_agent_radius(slot, float(radius))
        sim.set_agent_max_speed(slot, float(speed))
        return slot

    def _park(self, slot: int) -> None:
        """Move a leaving agent's RVO2 slot out of everyone's reach, at rest, until it is reused."""
        spacing = 2.0 * (self.config.neighbour_distance_m + 1.0)  # parked slots never neighbour each other
        self._sim.set_agent_position(slot, (_PARKING_M - spacing * slot, _PARKING_M))
        self._sim.set_agent_velocity(slot, (0.0, 0.0))
        self._sim.set_agent_pref_velocity(slot, (0.0, 0.0))
        heapq.heappush(self._free_slots, slot)

    def _set(self, **arrays: np.ndarray) -> None:
        self._arrays = arrays
        self._freeze()

    def _append(self, **arrays: np.ndarray) -> None:
        self._set(**{name: np.concatenate([self._arrays[name], arrays[name]]) for name in self._arrays})

    def _freeze(self) -> None:
        for array in self._arrays.values():
            array.flags.writeable = False


_PARKING_M = -1.0e5
"""Where parked RVO2 agents wait, far south-west of any map (float32 still resolves it to ~1 cm)."""


def add_rvo_agent(
    sim: pyrvo.RVOSimulator,
    config: CrowdConfig,
    position: np.ndarray,
    radius: float,
    speed: float,
    velocity: np.ndarray = _AT_REST,
) -> int:
    """Add one ORCA agent with the crowd's neighbourhood and horizons; its RVO2 index."""
    return sim.add_agent(
        position.tolist(),
        config.neighbour_distance_m,
        config.max_neighbours,
        config.time_horizon_s,
        config.obstacle_time_horizon_s,
        float(radius),
        float(speed),
        velocity.tolist(),
    )


def _edge_pairs(rng: np.random.Generator, shape: tuple[int, int], half: float) -> tuple[np.ndarray, ...]:
    """Start and goal points on opposite edges of the square ``[-half, half]²``, ``shape + (2,)`` each."""
    axis = rng.integers(0, 2, size=shape)  # 0: start on the back or front edge; 1: on a side edge
    side = rng.choice(np.array([-half, half]), size=shape)
    along_start = rng.uniform(-half, half, size=shape)
    along_goal = rng.uniform(-half, half, size=shape)
    start = np.where(axis[..., None] == 0, _stack(side, along_start), _stack(along_start, side))
    goal = np.where(axis[..., None] == 0, _stack(-side, along_goal), _stack(along_goal, -side))
    return start, goal


def _stack(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.stack([x, y], axis=-1)


def _clear_of(points: np.ndarray, need: np.ndarray, others: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Whether each of ``(..., 2)`` points keeps ``need`` (its radius plus a gap) from every other disc."""
    if len(others) == 0:
        return np.ones(points.shape[:-1], dtype=bool)
    gaps = np.linalg.norm(points[..., None, :] - others, axis=-1) - radii
    return np.all(gaps >= np.asarray(need)[..., None], axis=-1)
