"""Running a policy through whole episodes, and what an episode leaves behind for the paper's metrics.

One loop serves every caller: evaluation, rendering (an :class:`Observer`) and tests. Besides the end event
it keeps the robot's path length, the smallest gap to each entity type over the episode, and the
danger-distance samples of the paper's DD: each step's smallest gap to an agent type when it lies in
[0, ``DANGER_M``) (a gap below 0 is a collision, which ends the episode and is counted by CR instead).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from hmp.sim.controllers import Policy
from hmp.sim.entities import AGENT_TYPES, EntityType
from hmp.sim.env import CrowdNavEnv

DANGER_M = 0.30
"""The paper's danger threshold: robot–agent gaps below it are danger interactions (DD)."""
Observation = dict[str, np.ndarray]
"""The env's observation: ``robot``, ``entities`` and ``mask`` arrays."""
LETTERS = tuple(kind.letter for kind in EntityType)
"""Entity letters A, B, C, O, in the one-hot order."""


class Observer(Protocol):
    """Watches an episode being run: the reset's observation, then every step's."""

    def started(self, env: CrowdNavEnv, observation: Observation) -> None: ...

    def stepped(
        self, env: CrowdNavEnv, observation: Observation, reward: float, info: dict[str, Any], done: bool
    ) -> None: ...


@dataclass(frozen=True)
class EpisodeResult:
    """How one episode ended, and the distances the metrics need."""

    episode_id: str
    outcome: str
    """``success``, ``collision`` or ``timeout``."""
    hit: str | None
    """The entity type hit (A, B, C, O) on a collision."""
    elapsed_s: float
    steps: int
    path_length_m: float = 0.0
    """Distance the robot drove."""
    min_gap_m: dict[str, float] = field(default_factory=dict)
    """Smallest gap to each entity type over the episode (inf where none was ever present)."""
    danger_m: dict[str, tuple[float, ...]] = field(default_factory=dict)
    """Per agent type, the gaps of the steps that were danger interactions (see the module docstring)."""


def run_episode(
    env: CrowdNavEnv,
    policy: Policy,
    episode_id: str,
    seed: int = 0,
    observer: Observer | None = None,
) -> EpisodeResult:
    """Run one episode to its end event with a policy, telling ``observer`` of the start and each step."""
    observation, _ = env.reset(seed=seed, options={"episode": episode_id})
    if observer is not None:
        observer.started(env, observation)
    steps, length = 0, 0.0
    closest = dict.fromkeys(LETTERS, np.inf)
    danger: dict[str, list[float]] = {kind.letter: [] for kind in AGENT_TYPES}
    while True:
        before = env.robot.position
        observation, reward, terminated, truncated, info = env.step(policy.act(env))
        steps += 1
        length += float(np.linalg.norm(env.robot.position - before))
        for letter, gap in info["min_gaps_m"].items():
            closest[letter] = min(closest[letter], gap)
            if letter in danger and 0.0 <= gap < DANGER_M:
                danger[letter].append(gap)
        done = terminated or truncated
        if observer is not None:
            observer.stepped(env, observation, reward, info, done)
        if done:
            return EpisodeResult(
                episode_id,
                info["outcome"],
                info["hit"],
                info["elapsed_s"],
                steps,
                length,
                closest,
                {letter: tuple(gaps) for letter, gaps in danger.items()},
            )
