"""Episode collection: tasks drawn from the run seed, run by joblib workers, returned as whole trajectories.

An episode's map, crowd and exploration come from the run seed and the episode's index alone, so serial
and parallel collection (loky here, Dask across machines) give the same transitions in the same order.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from hmp.data import DataSpec
from hmp.learning.choices import ChoiceRecorder, Choices
from hmp.learning.config import HmpConfig
from hmp.learning.device import resolve_device
from hmp.learning.inference import network_value
from hmp.learning.model import network_from
from hmp.learning.policy import ValueFunction, ValuePolicy
from hmp.learning.replay import ReplayMemory
from hmp.learning.threads import start_episode_worker
from hmp.sim.controllers import teacher
from hmp.sim.env import CrowdNavEnv
from hmp.sim.lockstep import BatchedValue, run_lockstep
from hmp.sim.rollout import EpisodeResult, Observation, run_episode
from pipeline.base.backends import Backend, parallel
from pipeline.frozen.dataset import city_of


@dataclass(frozen=True)
class EpisodeTask:
    """One episode to collect: which, with what crowd seed and exploration."""

    index: int
    """Its number in the run's phase (imitation or V-learning): fixes its map, crowd and exploration."""
    episode_id: str
    seed: int
    epsilon: float


@dataclass(frozen=True)
class EpisodePool:
    """The episodes a run draws its tasks from, and with what weights (``None``: every episode alike)."""

    ids: Sequence[str]
    weights: np.ndarray | None = None

    @classmethod
    def by_city(cls, ids: Sequence[str], exponent: float) -> EpisodePool:
        """An episode of a city with n of the episodes drawn with weight n^−exponent: 0 draws every episode
        alike, 1 every city alike, so that a city with most of the maps does not make most of the
        training (the tempered sampling of multilingual language models)."""
        if exponent == 0:
            return cls(ids)
        cities = [city_of(i) for i in ids]
        counts = Counter(cities)
        weights = np.array([counts[c] ** -exponent for c in cities])
        return cls(ids, weights / weights.sum())

    def draw(self, rng: np.random.Generator) -> str:
        if self.weights is None:  # the draw runs made before weights existed: they resume as they were
            return self.ids[int(rng.integers(len(self.ids)))]
        return self.ids[int(rng.choice(len(self.ids), p=self.weights))]


@dataclass
class Trajectory:
    """One collected episode: the states before each action, the rewards, the state after the last step,
    and how it ended."""

    index: int
    robot: np.ndarray
    entities: np.ndarray
    mask: np.ndarray
    reward: np.ndarray
    final: tuple[np.ndarray, np.ndarray, np.ndarray]
    """Robot, entities and mask after the last step: what a truncated episode bootstraps from."""
    result: EpisodeResult
    choices: Choices | None = None
    """The teacher's choices along the episode, when it was collected with a labelling teacher."""

    def terminated(self, timeout_terminal: bool) -> bool:
        """Ended by success or collision, or by the time limit where that is terminal too
        (``TrainConfig.timeout_terminal``; else a timeout only truncates, see :mod:`hmp.learning.replay`)."""
        return timeout_terminal or self.result.outcome != "timeout"

    def new_memory(self, capacity: int) -> ReplayMemory:
        """An empty replay memory for states shaped like this episode's."""
        return ReplayMemory(capacity, self.robot.shape[1], self.entities.shape[1], self.entities.shape[2])

    def push_to(self, memory: ReplayMemory, timeout_terminal: bool, value: np.ndarray | None = None) -> None:
        """Into ``memory``, with ``value`` as its steps' stored targets if given."""
        ended = self.terminated(timeout_terminal)
        memory.push_episode(self.robot, self.entities, self.mask, self.reward, ended, self.final, value)

    def returns(self, discount: float) -> np.ndarray:
        """Discounted returns Σ_k discount^k · r_(t+k): the imitation targets."""
        return discounted_returns(self.reward, np.arange(len(self.reward)) == len(self.reward) - 1, discount)


def discounted_returns(reward: np.ndarray, last: np.ndarray, discount: float) -> np.ndarray:
    """Σ_k discount^k · r_(t+k) up to the end of each row's episode, the rows where ``last`` ending one."""
    out = np.empty(len(reward))
    running = 0.0
    for t in range(len(reward) - 1, -1, -1):
        running = reward[t] + discount * (0.0 if last[t] else running)
        out[t] = running
    return out


def demonstrations_in(memory: ReplayMemory, discount: float) -> tuple[np.ndarray, ...] | None:
    """The imitation examples (robot, entities, mask, return) back from a memory that holds only the
    demonstrations, as they were pushed; None if the ring is full, so some may be gone. Resuming in the
    middle of imitation reads them here instead of running the demonstrations again."""
    if memory.size >= memory.capacity:
        return None
    rows = slice(0, memory.size)
    sampled = memory.sampled[rows]
    last = memory.done[rows] | np.append(~sampled[1:], True)  # a terminal row, or before a bootstrap row
    returns = discounted_returns(memory.reward[rows], last, discount)
    states = (memory.robot[rows], memory.entities[rows], memory.mask[rows])
    return (*(a[sampled] for a in states), returns[sampled].astype(np.float32))


class Recorder:
    """An :class:`~hmp.sim.rollout.Observer` keeping the observation before every action and its reward."""

    def __init__(self) -> None:
        self.observations: list[Observation] = []
        self.rewards: list[float] = []

    def started(self, env: CrowdNavEnv, observation: Observation) -> None:
        self.observations = [observation]
        self.rewards = []

    def stepped(
        self, env: CrowdNavEnv, observation: Observation, reward: float, info: dict[str, Any], done: bool
    ) -> None:
        self.rewards.append(reward)
        self.observations.append(observation)  # the last one is the state after the last step

    def trajectory(self, index: int, result: EpisodeResult) -> Trajectory:
        def stack(key: str, dtype: type) -> np.ndarray:
            return np.stack([o[key] for o in self.observations[:-1]]).astype(dtype)

        last = self.observations[-1]
        final = (
            last["robot"].astype(np.float32),
            last["entities"].astype(np.float32),
            last["mask"].astype(bool),
        )
        reward = np.asarray(self.rewards, np.float32)
        return Trajectory(index, stack("robot", np.float32), stack("entities", np.float32),
                          stack("mask", bool), reward, final, result)  # fmt: skip


def episode_tasks(
    pool: EpisodePool, seed: int, phase: int, start: int, count: int, epsilon: Callable[[int], float]
) -> list[EpisodeTask]:
    """Tasks ``start .. start + count − 1`` of a phase (0 imitation, 1 V-learning, 2 DAgger, 3 DAgger in
    V-learning), each its own draw from ``pool``."""
    tasks = []
    for index in range(start, start + count):
        rng = np.random.default_rng([seed, phase, index])
        episode_id = pool.draw(rng)
        tasks.append(EpisodeTask(index, episode_id, int(rng.integers(2**63)), epsilon(index)))
    return tasks


_ENVS: dict[tuple[DataSpec, HmpConfig], list[CrowdNavEnv]] = {}
"""A worker's envs per dataset and config: built once per process, not once per round."""


def worker_envs(data: DataSpec, config: HmpConfig, count: int) -> list[CrowdNavEnv]:
    """``count`` envs of this process over one opened dataset (lockstep episodes need one each)."""
    envs = _ENVS.setdefault((data, config), [])
    while len(envs) < count:
        envs.append(CrowdNavEnv(envs[0].dataset if envs else data.open(), config))
    return envs[:count]


def collect(
    data: DataSpec,
    config: HmpConfig,
    weights: dict[str, torch.Tensor] | None,
    tasks: Sequence[EpisodeTask],
    label_stride: int = 0,
) -> list[Trajectory]:
    """A worker's share of a round: the ORCA demonstrator (``weights`` None) or the ε-greedy network
    drives; with ``label_stride``, the ORCA robot's choice is stored every that many steps. The network's
    episodes run ``[train] envs_per_worker`` at a time in lockstep (:mod:`hmp.sim.lockstep`), which
    gives the same trajectories as one at a time."""
    start_episode_worker()
    value = None
    if weights is not None:
        net = network_from(config.train.variant, weights, config.checkpoints.k)
        value = network_value(net, resolve_device(config.train.device), config.train.collect_runtime)
    lanes = min(config.train.envs_per_worker, len(tasks))
    if value is None or lanes <= 1:
        env = worker_envs(data, config, 1)[0]
        return [collect_one(env, task, config, value, label_stride) for task in tasks]
    batched = BatchedValue(value, start_episode_worker)
    return run_lockstep(
        lambda env, task: collect_one(env, task, config, batched, label_stride),
        tasks,
        worker_envs(data, config, lanes),
        batched,
    )


def collect_one(
    env: CrowdNavEnv,
    task: EpisodeTask,
    config: HmpConfig,
    value: ValueFunction | None,
    label_stride: int = 0,
) -> Trajectory:
    """One episode of :func:`collect` on ``env``: the teacher (an ORCA robot) drives if ``value`` is None,
    else the ε-greedy look-ahead over it, with the task's own generator."""
    demonstrator = teacher(config.train.teacher)
    if value is None:
        policy: Any = demonstrator
    else:
        rng = np.random.default_rng(task.seed)
        discount = config.discount(config.train.gamma)
        policy = ValuePolicy(value, discount, task.epsilon, rng, config.train.exploration)
    if label_stride:
        policy = labeller = ChoiceRecorder(demonstrator, None if value is None else policy, label_stride)
    recorder = Recorder()
    result = run_episode(env, policy, task.episode_id, task.seed, recorder)
    trajectory = recorder.trajectory(task.index, result)
    if label_stride:
        trajectory.choices = labeller.choices(env.max_entities)
    return trajectory


def collect_parallel(
    data: DataSpec,
    config: HmpConfig,
    weights: dict[str, torch.Tensor] | None,
    tasks: Sequence[EpisodeTask],
    backend: Backend,
    desc: str | None = None,
    label_stride: int = 0,
) -> list[Trajectory]:
    """Tasks spread over the backend's workers in small shares (so a bar named ``desc`` moves); the
    trajectories come back in task order, whoever ran them. ``label_stride``: as :func:`collect`."""
    # Small shares keep the bar moving; a share holds at least the episodes a worker runs in lockstep.
    size = max(1, math.ceil(len(tasks) / (4 * backend.workers)), config.train.envs_per_worker)
    shares = [list(tasks[i : i + size]) for i in range(0, len(tasks), size)]
    runner = parallel(backend, len(shares))
    done: list[Trajectory] = []
    with tqdm(total=len(tasks), desc=desc, unit="episode", disable=desc is None, leave=False) as bar:
        for batch in runner((collect, (data, config, weights, s, label_stride), {}) for s in shares):
            done += batch
            bar.update(len(batch))
    return sorted(done, key=lambda t: t.index)
