"""The crowd: adults, bicycles and children driven by ORCA (RVO2), spawned ahead of the robot, blind to it.

Why slots are parked instead of removed, why RVO2 holds only a window of obstacles, how agents route around
buildings and how a spawn fills up: ``docs/simulator.md``.
"""

from __future__ import annotations

import functools
import heapq
from collections.abc import Callable, Iterable
from dataclasses import dataclass, fields

import numpy as np
import pyrvo

from hmp.sim.entities import AGENT_TYPES, EntityType
from hmp.sim.geometry import from_robot_frame, goal_angle
from hmp.sim.obstacles import StaticObstacles, rvo_rings
from pipeline.base.tables import InvalidSetting

ROUTINGS = ("path", "straight")
"""How agents head for their goals: :attr:`CrowdConfig.routing`."""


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
    spawn_tries: int = 1024
    """Candidate placements per new agent before it is skipped, drawn 64 at a time for the agents not yet
    placed: a square whose edges are mostly buildings still fills up, and spawning never hangs."""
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
    routing: str = "path"
    """How an agent heads for its goal (beyond the paper, which says nothing of it): ``"path"`` toward the
    next waypoint of its own shortest path round the buildings, planned at spawn on a 0.5 m grid
    (:mod:`hmp.sim.routing`), and only to goals it can reach; ``"straight"`` straight at the goal, as in
    ORCA's examples and CrowdNav. "path" by default, from bench/crowd.py on Helsinki (12 per spawn):
    "straight" sends 31 % of the agents into a building first and 8 % to goals they cannot reach, and 3.5 %
    stall against a wall for 5 s or more; "path" none of these, for 4 % fewer agents placed (squares whose
    opposite edges no street joins) and 1.05× the step + look-ahead time at 24 agents (bench/sim.py)."""

    def __post_init__(self) -> None:
        if self.routing not in ROUTINGS:
            raise InvalidSetting(
                "routing", f"{self.routing!r}: must be one of {', '.join(map(repr, ROUTINGS))}"
            )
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


@dataclass(frozen=True)
class Move:
    """The last step of every agent alive when it began, those that left on it included: what the robot's
    gaps over [t − Δt, t] are measured against."""

    before: np.ndarray
    """``(n, 2)`` centres at t − Δt."""
    after: np.ndarray
    """``(n, 2)`` centres at t (where a leaver was when it left)."""
    radii: np.ndarray
    types: np.ndarray


class Crowd:
    """The living agents of one episode, deterministic given ``rng``. Its one job is their state: parallel
    arrays in a stable order (oldest first) that :meth:`spawn` adds to and :meth:`step` advances by ORCA,
    retiring the agents that leave. Where new agents go is :class:`SpawnSquare`'s and :func:`place_agents`'s
    to say; the RVO2 simulator that moves them is :class:`OrcaWindow`.

    Each step, call :meth:`spawn` when :attr:`spawn_due` (t = 0 and every ``spawn_period_steps``), then
    :meth:`step`. Arrays are read-only and replaced, not mutated, by each step and spawn, so a reference
    kept from an earlier step still holds that step's state.
    """

    def __init__(self, config: CrowdConfig, obstacles: StaticObstacles, rng: np.random.Generator):
        self.config = config
        self.obstacles = obstacles
        self._rng = rng
        self._orca = OrcaWindow(config, obstacles)
        self.steps = 0
        """Steps taken since t = 0."""
        self.placed = dict.fromkeys(AGENT_TYPES, 0)
        """Agents placed so far, per type."""
        self.skipped = dict.fromkeys(AGENT_TYPES, 0)
        """Agents that could not be placed in ``spawn_tries`` tries, per type."""
        self.replanned = 0
        """Routes planned again because a building came between an agent and its next waypoint."""
        self.last_move: Move | None = None
        """The last :meth:`step` of the agents alive at its start (None before the first)."""
        self._spawned_at = -1
        self._next_id = 0
        # Every route planned in the episode, one after the other: an agent heads for row "route" and its
        # goal is row "route_end" (with routing "straight" the route is the goal alone).
        self._waypoints = np.empty((0, 2))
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
            route=np.empty(0, dtype=np.int64),
            route_end=np.empty(0, dtype=np.int64),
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

    @property
    def targets(self) -> np.ndarray:
        """``(n, 2)`` the waypoint each agent heads for: the next one of its route, its goal at the end."""
        return self._waypoints[self._arrays["route"]]

    def route(self, index: int) -> np.ndarray:
        """``(k, 2)`` the waypoints the ``index``-th living agent has still to pass, its goal last."""
        return self._waypoints[self._arrays["route"][index] : self._arrays["route_end"][index] + 1]

    def __len__(self) -> int:
        return len(self._arrays["id"])

    @property
    def spawn_due(self) -> bool:
        """Whether this step is a spawn step (t = 0 and every period) that has not spawned yet."""
        return self.steps % self.config.spawn_period_steps == 0 and self._spawned_at != self.steps

    def spawn(self, robot_position: np.ndarray, robot_goal: np.ndarray) -> int:
        """Add each type's agents per spawn in the square ahead of the robot (:class:`SpawnSquare`); return
        how many were placed.

        Each agent's radius and speed are drawn first, then its start and goal (:func:`place_agents`): the
        first candidate whose start keeps clear of the robot, the agents and the obstacles, whose goal is
        free and, with routing "path", reachable. An agent without one is skipped and counted in
        :attr:`skipped`. If the square or a new route leaves the window of obstacles RVO2 holds, the window
        moves first (:meth:`_cover`).
        """
        robot = np.asarray(robot_position, dtype=float)
        square = SpawnSquare.ahead_of(robot, np.asarray(robot_goal, dtype=float), self.config.spawn_square_m)
        kinds = spawn_kinds(self.config)
        radius, speed = draw_bodies(self._rng, self.config, kinds)
        self._cover(np.concatenate([square.corners, self.positions, self._pending_waypoints()]))
        admissible = functools.partial(self._admissible, robot)
        start, goal, placed = place_agents(self._rng, self.config, square, radius, admissible)
        for kind, was_placed in zip(kinds.tolist(), placed.tolist(), strict=True):
            (self.placed if was_placed else self.skipped)[EntityType(kind)] += 1
        count = self._add(square, start[placed], goal[placed], radius[placed], speed[placed], kinds[placed])
        self._spawned_at = self.steps
        return count

    def _admissible(
        self, robot: np.ndarray, starts: np.ndarray, goals: np.ndarray, radius: np.ndarray
    ) -> np.ndarray:
        """Which of ``(n, tries, 2)`` candidate starts and goals of agents of ``(n,)`` radii may be used,
        checked against what exists before this spawn, all at once, the costly checks last."""
        cfg = self.config
        radii = np.broadcast_to(radius[:, None], starts.shape[:-1])
        need = radii + cfg.spawn_gap_m
        ok = np.linalg.norm(starts - robot, axis=-1) >= radii + cfg.spawn_robot_gap_m
        ok &= _clear_of(starts, need, self.positions, self.radii)
        if cfg.routing == "path":  # the routing grid is at hand: drop what it shows deep in a building
            routing = self.obstacles.routing
            clearance = routing.clearance_at
            slack = _RASTER_SLACK_M
            ok[ok] = (clearance(starts[ok]) + slack >= need[ok]) & (clearance(goals[ok]) + slack >= radii[ok])
            ok[ok] = routing.reachable(starts[ok], goals[ok], radii[ok])
        room = self._orca.near.room_m  # within the window: the same as the whole map's up to its margin
        ok[ok] = (room(starts[ok]) >= need[ok]) & (room(goals[ok]) >= radii[ok])
        return ok

    def _add(
        self,
        square: SpawnSquare,
        start: np.ndarray,
        goal: np.ndarray,
        radius: np.ndarray,
        speed: np.ndarray,
        kinds: np.ndarray,
    ) -> int:
        """The placed agents joined to the living ones, each with its route and an RVO2 slot; how many."""
        count = len(start)
        routes = [self._plan(start[j], goal[j], radius[j]) for j in range(count)]
        if self.config.routing == "path":
            self._cover(np.concatenate([square.corners, self.positions, self._pending_waypoints(), *routes]))
        slots = [self._orca.take_slot(start[j], radius[j], speed[j]) for j in range(count)]
        lengths = np.array([len(r) for r in routes], dtype=np.int64)
        first = len(self._waypoints) + np.cumsum(lengths) - lengths  # each new route's first row
        self._waypoints = np.concatenate([self._waypoints, *routes])
        self._append(
            position=start,
            velocity=np.zeros((count, 2)),
            goal=goal,
            radius=radius,
            speed=speed,
            kind=kinds,
            age=np.zeros(count, dtype=np.int64),
            id=self._next_id + np.arange(count, dtype=np.int64),
            slot=np.array(slots, dtype=np.int64),
            route=first,
            route_end=first + lengths - 1,
        )
        self._next_id += count
        return count

    def _plan(self, start: np.ndarray, goal: np.ndarray, radius: float) -> np.ndarray:
        """An agent's waypoints: its shortest path with routing "path" (reachable, as spawn checked), else
        its goal alone."""
        if self.config.routing == "path":
            route = self.obstacles.routing.route(start, goal, radius)
            if route is not None:
                return route
        return goal[None, :]

    def _pending_waypoints(self) -> np.ndarray:
        """``(m, 2)`` the waypoints the living agents have still to pass, their goals included."""
        route, end = self._arrays["route"].tolist(), self._arrays["route_end"].tolist()
        rows = [np.arange(a, b + 1) for a, b in zip(route, end, strict=True)]
        return self._waypoints[np.concatenate(rows)] if rows else np.empty((0, 2))

    def step(self) -> None:
        """Advance Δt: every agent heads for its next waypoint at its preferred speed and ORCA resolves
        conflicts; agents that reach their goal (within their radius) or reach their lifetime leave."""
        self.steps += 1
        before, radii, types = self.positions, self.radii, self.types
        if len(self) == 0:
            self.last_move = Move(before, before, radii, types)
            return
        cfg = self.config
        if cfg.routing == "path":
            self._follow_routes()
        route, route_end = self._arrays["route"], self._arrays["route_end"]
        to_target = self._waypoints[route] - self.positions
        distance = np.linalg.norm(to_target, axis=1)
        # Preferred velocity: toward the waypoint at the preferred speed, slower for the goal's last stretch.
        stretch = np.where(route == route_end, distance / cfg.dt_s, np.inf)
        scale = np.minimum(self.preferred_speeds, stretch) / np.maximum(distance, 1e-9)
        slots = self._arrays["slot"].tolist()
        position, velocity = self._orca.step(slots, (to_target * scale[:, None]).tolist())
        self.last_move = Move(before, position, radii, types)
        age = self.ages + 1
        arrived = np.linalg.norm(self.goals - position, axis=1) <= self.radii
        self._arrays = {**self._arrays, "position": position, "velocity": velocity, "age": age}
        leaving = arrived | (age >= cfg.lifetime_steps)
        if leaving.any():
            for slot in self._arrays["slot"][leaving].tolist():
                self._orca.park(slot)
            self._set(**{name: array[~leaving] for name, array in self._arrays.items()})
        self._freeze()

    def _follow_routes(self) -> None:
        """Move each agent's target along its route, and plan again the routes of agents whose target a
        building now hides (then RVO2's window must hold the new waypoints too)."""
        routing, arrays = self.obstacles.routing, self._arrays
        route, hidden = routing.advance(
            self.positions, self.radii, arrays["route"], arrays["route_end"], self._waypoints
        )
        route_end, replanned = arrays["route_end"].copy(), False
        for a in np.flatnonzero(hidden).tolist():
            new = routing.route(self.positions[a], self.goals[a], float(self.radii[a]))
            if new is None:  # squeezed where no free cell is near: keep the old route and try again later
                continue
            route[a], route_end[a] = len(self._waypoints), len(self._waypoints) + len(new) - 1
            self._waypoints = np.concatenate([self._waypoints, new])
            self.replanned += 1
            replanned = True
        route.flags.writeable = route_end.flags.writeable = False
        self._arrays = {**arrays, "route": route, "route_end": route_end}
        if replanned:
            self._cover(np.concatenate([self.positions, self._pending_waypoints()]))

    def _cover(self, points: np.ndarray) -> None:
        """Make RVO2 hold the obstacles around ``points`` (the spawn square, the agents and their goals):
        where its window moves, the living agents take the new simulator's slots, in order."""
        columns = (self.positions, self.radii, self.preferred_speeds, self.velocities)
        slots = self._orca.cover(points, zip(*columns, strict=True))
        if slots is not None:
            self._set(**{**self._arrays, "slot": np.array(slots, dtype=np.int64)})

    def _set(self, **arrays: np.ndarray) -> None:
        self._arrays = arrays
        self._freeze()

    def _append(self, **arrays: np.ndarray) -> None:
        self._set(**{name: np.concatenate([self._arrays[name], arrays[name]]) for name in self._arrays})

    def _freeze(self) -> None:
        for array in self._arrays.values():
            array.flags.writeable = False


Agent = tuple[np.ndarray, float, float, np.ndarray]
"""An agent as RVO2 takes it: position, radius, preferred (and top) speed, velocity."""


class OrcaWindow:
    """The RVO2 simulator that moves a crowd: it holds the obstacles in a window around the crowd, and one
    agent slot per living agent, a leaver's slot parked until a new agent takes it (``docs/simulator.md``
    says why both)."""

    def __init__(self, config: CrowdConfig, obstacles: StaticObstacles):
        self.config = config
        self.obstacles = obstacles
        self.sim = pyrvo.RVOSimulator()  # replaced, with the obstacles around the crowd, at each spawn
        self.window: tuple[float, ...] = (np.inf, np.inf, -np.inf, -np.inf)
        """(west, south, east, north) of the obstacles ``sim`` holds."""
        self.near = obstacles
        """The obstacles within the window."""
        self.free_slots: list[int] = []
        """Parked RVO2 agents, reused smallest first."""

    def cover(self, points: np.ndarray, agents: Iterable[Agent]) -> list[int] | None:
        """Hold the obstacles within the margin of ``points``. Where the window must move, a new simulator
        takes the clipped obstacles and ``agents``, in order, and their new slots are returned (None where
        the window already held them): RVO2 cannot drop obstacles, and its processing is what makes the
        window pay."""
        margin = self.config.obstacle_margin_m
        low, high = points.min(axis=0) - margin, points.max(axis=0) + margin
        west, south, east, north = self.window
        if west <= low[0] and south <= low[1] and high[0] <= east and high[1] <= north:
            return None
        self.window = (float(low[0]), float(low[1]), float(high[0]), float(high[1]))
        self.near = self.obstacles.clip(self.window)
        self.sim = pyrvo.RVOSimulator()
        self.sim.set_time_step(self.config.dt_s)
        for ring in rvo_rings(list(self.near.polygons)):
            self.sim.add_obstacle(ring.tolist())
        self.sim.process_obstacles()  # the obstacle kd-tree: once per window, never per step
        self.free_slots = []
        return [self.take_slot(*agent) for agent in agents]

    def take_slot(
        self, position: np.ndarray, radius: float, speed: float, velocity: np.ndarray = _AT_REST
    ) -> int:
        """An RVO2 agent for a new agent: a parked one, else a new one."""
        cfg, sim = self.config, self.sim
        if not self.free_slots:
            return add_rvo_agent(sim, cfg, position, radius, speed, velocity)
        slot = heapq.heappop(self.free_slots)
        if not 0 <= slot < sim.get_num_agents():  # an out-of-range index would crash the process
            raise RuntimeError(f"RVO2 agent {slot} does not exist; it holds {sim.get_num_agents()}")
        sim.set_agent_position(slot, position.tolist())
        sim.set_agent_velocity(slot, velocity.tolist())
        sim.set_agent_radius(slot, float(radius))
        sim.set_agent_max_speed(slot, float(speed))
        return slot

    def step(self, slots: list[int], preferred: list[list[float]]) -> tuple[np.ndarray, np.ndarray]:
        """One ORCA step of the agents in ``slots`` toward their ``preferred`` velocities: their positions
        and velocities after it."""
        sim = self.sim
        for slot, v in zip(slots, preferred, strict=True):
            sim.set_agent_pref_velocity(slot, v)
        sim.do_step()
        position = np.array([sim.get_agent_position(slot).to_tuple() for slot in slots])
        velocity = np.array([sim.get_agent_velocity(slot).to_tuple() for slot in slots])
        return position, velocity

    def park(self, slot: int) -> None:
        """Move a leaving agent's RVO2 slot out of everyone's reach, at rest, until it is reused."""
        spacing = 2.0 * (self.config.neighbour_distance_m + 1.0)  # parked slots never neighbour each other
        self.sim.set_agent_position(slot, (_PARKING_M - spacing * slot, _PARKING_M))
        self.sim.set_agent_velocity(slot, (0.0, 0.0))
        self.sim.set_agent_pref_velocity(slot, (0.0, 0.0))
        heapq.heappush(self.free_slots, slot)


@dataclass(frozen=True)
class SpawnSquare:
    """The square a spawn's agents start and aim across: its centre half its side ahead of the robot along
    the robot-to-goal direction, its axes along that direction."""

    centre: np.ndarray
    angle_rad: float
    half_m: float
    """Half its side."""

    @classmethod
    def ahead_of(cls, robot: np.ndarray, goal: np.ndarray, side_m: float) -> SpawnSquare:
        """The square of side ``side_m`` ahead of a robot at ``robot`` heading for ``goal``."""
        angle = float(goal_angle(robot, goal)) if np.any(goal != robot) else 0.0
        half = side_m / 2
        return cls(robot + half * np.array([np.cos(angle), np.sin(angle)]), angle, half)

    @property
    def corners(self) -> np.ndarray:
        """``(4, 2)`` its corners in the map frame."""
        h = self.half_m
        return from_robot_frame(np.array([[-h, -h], [h, -h], [h, h], [-h, h]]), self.centre, self.angle_rad)

    def edge_pairs(self, rng: np.random.Generator, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """Candidate starts and goals on opposite edges (edge pair, side and points uniform), ``shape + (2,)``
        each, in the map frame."""
        starts, goals = _edge_pairs(rng, shape, self.half_m)
        return from_robot_frame(starts, self.centre, self.angle_rad), from_robot_frame(
            goals, self.centre, self.angle_rad
        )


def spawn_kinds(config: CrowdConfig) -> np.ndarray:
    """``(n,)`` int8 the type of each agent a spawn adds, type by type."""
    return np.array([k for k in AGENT_TYPES for _ in range(config.per_spawn(k))], dtype=np.int8)


def draw_bodies(
    rng: np.random.Generator, config: CrowdConfig, kinds: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(n,)`` radii and ``(n,)`` preferred speeds of agents of ``kinds``, uniform in their type's ranges
    (all radii drawn first, then all speeds)."""
    low_r, high_r = np.array([config.radius_range(EntityType(k)) for k in kinds]).reshape(-1, 2).T
    low_v, high_v = np.array([config.speed_range(EntityType(k)) for k in kinds]).reshape(-1, 2).T
    return rng.uniform(low_r, high_r), rng.uniform(low_v, high_v)


Admissible = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``(starts (n, tries, 2), goals (n, tries, 2), radii (n,)) -> (n, tries)`` which candidates may be used."""


def place_agents(
    rng: np.random.Generator,
    config: CrowdConfig,
    square: SpawnSquare,
    radius: np.ndarray,
    admissible: Admissible,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(n, 2)`` starts and goals of agents of ``radius`` on the square's edges, and ``(n,)`` whether each
    was placed. Candidates are drawn :data:`_SPAWN_BATCH` at a time per agent not yet placed, up to
    ``spawn_tries``; the first that is ``admissible`` and clears the agents placed before it is kept."""
    n = len(radius)
    start, goal = np.zeros((n, 2)), np.zeros((n, 2))
    placed = np.zeros(n, dtype=bool)
    for tries in _batches(config.spawn_tries, _SPAWN_BATCH):
        left = np.flatnonzero(~placed)
        if len(left) == 0:
            break
        starts, goals = square.edge_pairs(rng, (len(left), tries))
        ok = admissible(starts, goals, radius[left])
        # New agents must also clear each other (those placed in earlier batches too): a short loop.
        for row, i in enumerate(left.tolist()):
            need = radius[i] + config.spawn_gap_m
            candidates = ok[row] & _clear_of(starts[row], need, start[placed], radius[placed])
            if candidates.any():
                pick = int(np.argmax(candidates))  # the first good try
                start[i], goal[i], placed[i] = starts[row, pick], goals[row, pick], True
    return start, goal, placed


_RASTER_SLACK_M = 0.5
"""The routing raster's clearance is within ~0.3 m of the exact room; below the room needed by more than
this, a candidate is dropped before the exact (and costly) distance to the polygons is taken."""

_SPAWN_BATCH = 64
"""Candidates drawn at once per agent still to place: most agents find a place in the first batch."""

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


def _batches(total: int, size: int) -> list[int]:
    """``total`` split into batches of ``size``, the last one smaller."""
    return [min(size, total - done) for done in range(0, total, size)]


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
