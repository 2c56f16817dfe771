"""Baseline robot policies over :class:`~hmp.sim.env.CrowdNavEnv`'s 81 actions: pure pursuit and ORCA.

Both follow the episode's A* path by pure pursuit: the robot's progress along the path only moves forward
(the nearest path point within a window ahead of the last one), and the target is the point a fixed arc
length ahead of it, the goal at the end. :class:`PathFollower` takes the action whose next position is
nearest that target and ignores the crowd; :class:`OrcaRobot` asks ORCA for a velocity toward it that
avoids the agents, then takes the safe action nearest that velocity. Both are deterministic: they read the
env's state and hold only the path progress of the current episode.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import pyrvo

from hmp.sim import checkpoints as cp
from hmp.sim.config import SimConfig
from hmp.sim.env import CrowdNavEnv
from hmp.sim.robot import step_all

POLICIES = ("path", "orca", "orca-goal")
"""Names of the baselines, as :func:`make_policy` and the CLI take them: ``orca-goal`` is the ORCA robot
driving straight for the goal (the teacher of the faithful SARL and EB-CADRL), ``orca`` along the A* path."""


class Policy(Protocol):
    """A controller: one action index per env state."""

    def act(self, env: CrowdNavEnv) -> int: ...


class PolicySource(Protocol):
    """A policy as evaluation takes it: a name for its records and a fresh policy per work item. Small and
    picklable, so that worker processes make their own (a baseline here, a saved network in learning)."""

    @property
    def name(self) -> str: ...

    @property
    def identity(self) -> str:
        """What the records were made by (a baseline's name, a saved network's sha256): records of the
        same name made by another identity are stale."""
        ...

    def make(self) -> Policy: ...

    def observing(self, config: SimConfig) -> SimConfig:
        """The simulator ``config`` as this policy is evaluated in: the same task, the policy's own view
        of it (a saved network's checkpoint features)."""
        ...


@dataclass
class Pursuit:
    """Pure-pursuit targets along one episode's A* path (restarted at every reset of the env)."""

    lookahead_m: float = 2.0
    """Arc length from the robot's progress point to its target: short enough not to cut building
    corners (A* keeps ~1 m from them), long enough to smooth the 8-connected staircase."""
    window_m: float = 5.0
    """Progress is searched this far ahead of the last progress point, so a path that folds back near
    itself cannot pull the robot back to an earlier stretch."""
    _episode: object = field(default=None, repr=False)
    _path: np.ndarray = field(default_factory=lambda: np.empty((0, 2)), repr=False)
    _arc: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    _progress: int = 0

    def target(self, env: CrowdNavEnv) -> np.ndarray:
        """The map-frame point ``lookahead_m`` of arc length ahead of the robot's progress on the path."""
        if env.episode is not self._episode or env.steps == 0:  # a new episode, or the same one reset
            self._start(env)
        path, arc = self._path, self._arc
        stop = int(np.searchsorted(arc, arc[self._progress] + self.window_m, side="right"))
        window = path[self._progress : max(stop, self._progress + 1)]
        nearest = int(np.argmin(np.linalg.norm(window - env.robot.position, axis=1)))
        self._progress += nearest
        return cp.at_arc(path, arc, np.array([arc[self._progress] + self.lookahead_m]))[0]

    def _start(self, env: CrowdNavEnv) -> None:
        episode = env.episode
        assert episode is not None, "reset the env first"
        self._episode = episode
        self._path = cp.path_to_metres(episode.path, episode.map.occupied.shape[0], episode.map.resolution_m)
        self._arc = cp.arc_length(self._path)
        self._progress = 0


@dataclass
class GoalTarget:
    """The goal itself as the target, for a robot that knows no global path (CrowdNav's ORCA demonstrator)."""

    def target(self, env: CrowdNavEnv) -> np.ndarray:
        return env.goal


def nearest_action(env: CrowdNavEnv, target: np.ndarray, allowed: np.ndarray | None = None) -> int:
    """The action (among ``allowed``, a boolean mask) whose next position lies nearest ``target``."""
    distance = np.linalg.norm(step_all(env.robot, env.actions, env.dt_s).position - target, axis=1)
    if allowed is not None:
        distance = np.where(allowed, distance, np.inf)
    return int(np.argmin(distance))


@dataclass
class PathFollower:
    """Pure pursuit along the A* path with no avoidance: the lower bound any crowd-aware policy must beat."""

    pursuit: Pursuit = field(default_factory=Pursuit)

    def act(self, env: CrowdNavEnv) -> int:
        return nearest_action(env, self.pursuit.target(env))


@dataclass
class OrcaRobot:
    """ORCA toward the pursuit point, among the agents within ``sensing_m``, snapped to a safe action.

    Why pyrvo and not a velocity-obstacle search over the 81 actions: ORCA chooses a continuous velocity
    that stays collision-free for ``time_horizon_s``, not only for the next Δt, so the robot starts giving
    way seconds before a crossing; the look-ahead sees one step. Each step builds a small private RVO2
    simulator (the robot plus the agents it sees, at their current positions and velocities, wanting to
    keep them) and reads the robot's new velocity. The agents ignore the invisible robot, while ORCA
    assumes they take half of each avoidance; the robot's radius is inflated by ``margin_m`` to make up
    for it. ORCA's velocity is then snapped to the nearest action's velocity, among the actions whose
    one-step gaps (agents at constant velocity, as :meth:`CrowdNavEnv.lookahead`, and the clearance field)
    exceed ``clearance_m``; if none does, the action with the widest gap. Buildings are left out of the
    private simulator: the A* path keeps clear of them and the gap filter refuses actions that hit one.
    """

    pursuit: Pursuit | GoalTarget = field(default_factory=Pursuit)
    sensing_m: float = 10.0
    """Agents farther than this are not seen (the observation's sensing range)."""
    time_horizon_s: float = 3.0
    """ORCA's horizon against agents."""
    margin_m: float = 0.3
    """Added to the robot's radius in ORCA, since the agents do not give way."""
    max_neighbours: int = 10
    clearance_m: float = 0.05
    """An action is safe when its one-step gap exceeds this, not just 0: the clearance field is sampled
    per call, and the env's single-step check can read a few millimetres lower than the 81-action one."""

    def act(self, env: CrowdNavEnv) -> int:
        target = self.pursuit.target(env)
        velocity = self.orca_velocity(env, self.preferred_velocity(env, target))
        return self.snap(env, velocity)

    def preferred_velocity(self, env: CrowdNavEnv, target: np.ndarray) -> np.ndarray:
        """Toward the pursuit point at v_pref, slower for the last step so the goal is not overshot."""
        v_pref, dt = env.config.robot.v_pref_m_s, env.dt_s
        to_goal = np.linalg.norm(env.goal - env.robot.position)
        offset = target - env.robot.position
        distance = float(np.linalg.norm(offset))
        speed = min(v_pref, to_goal / dt)
        return offset / distance * speed if distance > 1e-9 else np.zeros(2)

    def orca_velocity(self, env: CrowdNavEnv, preferred: np.ndarray) -> np.ndarray:
        """The robot's ORCA velocity among the agents it sees (the preferred one when it sees none)."""
        crowd, robot = env.crowd, env.robot
        near = np.linalg.norm(crowd.positions - robot.position, axis=1) <= self.sensing_m
        if not near.any():
            return preferred
        sim = pyrvo.RVOSimulator()
        sim.set_time_step(env.dt_s)
        horizon, neighbours = self.time_horizon_s, self.max_neighbours
        radius = env.config.robot.radius_m + self.margin_m
        v_pref = env.config.robot.v_pref_m_s
        me = sim.add_agent(
            robot.position.tolist(), self.sensing_m, neighbours, horizon, horizon, radius, v_pref,
            robot.velocity.tolist(),
        )  # fmt: skip
        sim.set_agent_pref_velocity(me, preferred.tolist())
        for position, velocity, r in zip(
            crowd.positions[near], crowd.velocities[near], crowd.radii[near], strict=True
        ):
            speed = float(np.linalg.norm(velocity)) + 1e-3
            agent = sim.add_agent(
                position.tolist(), self.sensing_m, neighbours, horizon, horizon, float(r), speed,
                velocity.tolist(),
            )  # fmt: skip
            sim.set_agent_pref_velocity(agent, velocity.tolist())
        sim.do_step()
        return np.array(sim.get_agent_velocity(me).to_tuple())

    def snap(self, env: CrowdNavEnv, velocity: np.ndarray) -> int:
        """The action nearest ``velocity`` among those whose next step keeps clear of everything.

        A step's gap is the least along its segment, its start included, so a robot standing closer than
        ``clearance_m`` to a wall has no step that clears it: there, the safe steps are those that come no
        closer than standing still (action 0) does. Without that rule the robot stood by the wall for good,
        and DAgger taught its learners to stand there too (reports/README.md, learning diagnosis)."""
        gaps = one_step_gaps(env)
        standing = gaps[0]
        safe = gaps >= standing if 0 < standing <= self.clearance_m else gaps > self.clearance_m
        if not safe.any():
            return int(np.argmax(gaps))
        target = env.robot.position + velocity * env.dt_s
        return nearest_action(env, target, safe)


def one_step_gaps(env: CrowdNavEnv) -> np.ndarray:
    """``(81,)`` each action's smallest gap over the next step, to agents (constant velocity) and walls."""
    nxt = step_all(env.robot, env.actions, env.dt_s).position
    return env.candidate_gaps(nxt).min(axis=-1)


@dataclass(frozen=True)
class Baseline:
    """A baseline by name (one of :data:`POLICIES`) as a :class:`PolicySource`: refused at once if unknown."""

    name: str

    def __post_init__(self) -> None:
        if self.name not in POLICIES:
            raise ValueError(f"unknown policy {self.name!r}; policies are {', '.join(POLICIES)}")

    @property
    def identity(self) -> str:
        return self.name

    def make(self) -> Policy:
        if self.name == "path":
            return PathFollower()
        return teacher("goal" if self.name == "orca-goal" else "path")

    def observing(self, config: SimConfig) -> SimConfig:
        return config  # the baselines read the path and the crowd, not the observation


def teacher(kind: str) -> OrcaRobot:
    """The ORCA robot of ``[train] teacher``: along the A* path (``path``) or straight for the goal
    (``goal``)."""
    return OrcaRobot(GoalTarget()) if kind == "goal" else OrcaRobot()


def make_policy(name: str) -> Policy:
    """A fresh baseline by name (one of :data:`POLICIES`)."""
    return Baseline(name).make()
