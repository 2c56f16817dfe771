"""The teacher's choices: look-ahead candidates of visited states with the action the teacher took there.

Regressing V on discounted returns fits the values of the states the teacher passes, but acting ranks the
81 one-step successors of a state, whose values differ by ~0.015 (reports/README.md, learning diagnosis:
V's error is 0.3, ten times that, and the greedy action is the teacher's in 40 % of steps). A ranking loss
trains what acting uses: the softmax over the candidates' look-ahead scores R(s, a) + γ^(Δt·v_pref)·V(s'_a)
should put the teacher's action first (behaviour cloning through the value network, as DQfD's large-margin
loss does for Q). A state's candidates are stored as their :class:`~hmp.sim.env.CandidateScene` (the predicted
entities once, 81 robot poses), which is a 20th the size of their entity rows; the rows are rebuilt per
batch with the env's own :meth:`~hmp.sim.env.CandidateScene.entity_states`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from hmp.sim.controllers import Policy
from hmp.sim.env import CandidateScene, CrowdNavEnv, Lookahead
from pipeline.base.atomic import atomic_path


@dataclass
class ChoiceBatch:
    """``states`` sampled choices with ``candidates`` each, the teacher's candidate first, as arrays."""

    robot: np.ndarray
    """``(states · candidates, d)`` the candidates' next self states."""
    entities: np.ndarray
    """``(states · candidates, n, 11)``"""
    mask: np.ndarray
    """``(states · candidates, n)``"""
    reward: np.ndarray
    """``(states, candidates)`` each candidate's step reward."""
    done: np.ndarray
    """``(states, candidates)`` whether the candidate's step ends the episode (its score is its reward)."""
    actions: np.ndarray
    """``(states, candidates)`` the candidates' action indices, the teacher's first."""


@dataclass
class Choices:
    """Stored choices: per state, its 81 candidates' self states, rewards and ends, the scene their entity
    rows come from (padded to ``n`` rows with ``mask``), and the teacher's action."""

    robot: np.ndarray
    """``(N, 81, d)`` float32"""
    reward: np.ndarray
    """``(N, 81)`` float32"""
    done: np.ndarray
    """``(N, 81)`` bool"""
    positions: np.ndarray
    """``(N, n, 2)`` float32"""
    velocities: np.ndarray
    """``(N, n, 2)`` float32"""
    radii: np.ndarray
    """``(N, n)`` float32"""
    types: np.ndarray
    """``(N, n)`` int8"""
    mask: np.ndarray
    """``(N, n)`` bool: the rows in use."""
    robot_position: np.ndarray
    """``(N, 81, 2)`` float32"""
    angle_rad: np.ndarray
    """``(N, 81)`` float32"""
    action: np.ndarray
    """``(N,)`` int16: the teacher's action."""

    def __len__(self) -> int:
        return len(self.action)

    @classmethod
    def of(cls, looks: Sequence[Lookahead], actions: Sequence[int], rows: int) -> Choices:
        """Stored choices of look-aheads (entities padded to ``rows``) and the teacher's actions there."""
        if not looks:
            raise ValueError("no look-aheads to store")

        def padded(key: str, dtype: type) -> np.ndarray:
            parts = [getattr(look.scene, key) for look in looks]
            out = np.zeros((len(parts), rows, *parts[0].shape[1:]), dtype)
            for i, part in enumerate(parts):
                out[i, : len(part)] = part
            return out

        mask = np.zeros((len(looks), rows), bool)
        for i, look in enumerate(looks):
            mask[i, : len(look.scene.radii)] = True
        return cls(
            np.stack([look.robot for look in looks]).astype(np.float32),
            np.stack([look.reward for look in looks]).astype(np.float32),
            np.stack([look.done for look in looks]),
            padded("positions", np.float32),
            padded("velocities", np.float32),
            padded("radii", np.float32),
            padded("types", np.int8),
            mask,
            np.stack([look.scene.robot_position for look in looks]).astype(np.float32),
            np.stack([look.scene.angle_rad for look in looks]).astype(np.float32),
            np.asarray(actions, np.int16),
        )

    @classmethod
    def concatenate(cls, parts: Sequence[Choices]) -> Choices:
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)))

    def sample(
        self, rng: np.random.Generator, states: int, candidates: int, robot_radius_m: float
    ) -> ChoiceBatch:
        """``states`` choices (with replacement), each with the teacher's candidate first and
        ``candidates − 1`` others drawn without replacement (all 81 when ``candidates`` is 81)."""
        rows = rng.integers(len(self), size=states)
        actions = self.robot.shape[1]
        teacher = self.action[rows].astype(np.int64)
        others = np.argsort(rng.random((states, actions)) + (np.arange(actions) == teacher[:, None]), axis=1)
        picked = np.concatenate([teacher[:, None], others[:, : candidates - 1]], axis=1)
        pick = (rows[:, None], picked)
        scene = CandidateScene(
            self.positions[rows],
            self.velocities[rows],
            self.radii[rows],
            self.types[rows].astype(np.int64),
            self.robot_position[pick],
            self.angle_rad[pick],
        )
        entities = scene.entity_states(robot_radius_m).astype(np.float32)
        n = entities.shape[-2]
        mask = np.broadcast_to(self.mask[rows][:, None], (states, candidates, n))
        return ChoiceBatch(
            self.robot[pick].reshape(states * candidates, -1),
            entities.reshape(states * candidates, n, -1),
            mask.reshape(states * candidates, n),
            self.reward[pick],
            self.done[pick],
            picked,
        )

    def save(self, path: Path) -> None:
        with atomic_path(path) as tmp, tmp.open("wb") as out:
            np.savez(out, **{f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def load(cls, path: Path) -> Choices:
        with np.load(path) as saved:
            return cls(*(saved[f.name] for f in fields(cls)))


class ChoiceRecorder:
    """A policy that drives with ``driver`` while ``teacher`` says what it would do, storing every
    ``stride``-th state's look-ahead with the teacher's action (the teacher sees every state, so that its
    path progress follows the robot). With the teacher driving these are demonstrations; with the learner,
    DAgger's aggregated states, labelled where the learner's own mistakes lead."""

    def __init__(self, teacher: Policy, driver: Policy | None = None, stride: int = 1):
        self.teacher, self.driver, self.stride = teacher, driver, stride
        self.looks: list[Lookahead] = []
        self.actions: list[int] = []

    def act(self, env: CrowdNavEnv) -> int:
        label = self.teacher.act(env)
        if env.steps % self.stride == 0:
            self.looks.append(env.lookahead())
            self.actions.append(label)
        return label if self.driver is None else self.driver.act(env)

    def choices(self, rows: int) -> Choices | None:
        """The stored choices (entities padded to ``rows``), None if no state was stored."""
        return Choices.of(self.looks, self.actions, rows) if self.looks else None
