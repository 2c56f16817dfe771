"""Experience replay for deep V-learning: a ring of transitions stored as flat float32 arrays.

Each row is a state s_t with its reward r_t and whether the step ended the episode. The next state of a
row is the next row, so every state is stored once, not twice: whole episodes are pushed at once. An
episode that ended (success, collision, and by default a timeout, as the paper's reward and the look-ahead
have it) ends on a terminal row, whose successor is never read. With ``timeout_terminal = false`` an
episode cut by the time limit did not end: its last step bootstraps from the state after it (a timeout as
a truncation; the state holds no clock, so a terminal timeout teaches that where the clock ran out is
worth its proximity reward), so that state is pushed too, as a row that is never sampled itself. Either
way the row after an episode's last sampled row belongs to the episode, and when the ring wraps a row's
successor is overwritten only after the row itself.

A sample may look ``steps`` rows ahead (n-step returns): it sums the discounted rewards up to the episode's
end or ``steps`` rows, whichever comes first, and bootstraps from the row it stopped at. Walking forward
from a row stops at the first row marked done, which ends the row's own episode, so it never reads a row
of another episode or one the ring overwrote.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.base.atomic import atomic_path


@dataclass
class Batch:
    """Sampled transitions as arrays: states, their (n-step) discounted rewards, whether the episode ended
    within them, and the states to bootstrap from with their discount."""

    robot: np.ndarray
    entities: np.ndarray
    mask: np.ndarray
    reward: np.ndarray
    done: np.ndarray
    next_robot: np.ndarray
    next_entities: np.ndarray
    next_mask: np.ndarray
    next_discount: np.ndarray
    """γ^k of the state bootstrapped from, k rows ahead (k = 1 for a one-step sample)."""
    value: np.ndarray
    """The target each row was stored with (Algorithm 2's ``value_t``; NaN where none was)."""


class ReplayMemory:
    """A fixed-capacity ring of the latest transitions."""

    def __init__(self, capacity: int, robot_features: int, entity_rows: int, entity_features: int):
        self.capacity = capacity
        self.robot = np.zeros((capacity, robot_features), np.float32)
        self.entities = np.zeros((capacity, entity_rows, entity_features), np.float32)
        self.mask = np.zeros((capacity, entity_rows), bool)
        self.reward = np.zeros(capacity, np.float32)
        self.done = np.ones(capacity, bool)
        self.sampled = np.zeros(capacity, bool)
        """Rows that are transitions (not an episode's final, bootstrap-only state)."""
        self.value = np.full(capacity, np.nan, np.float32)
        """The target stored with each row, if any: a demonstration's return, or (``rl_targets = "stored"``)
        r_t + γ·V̂(s_(t+1)) from the target network when the episode was pushed."""
        self.head = 0
        """The next row to write."""
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def push_episode(
        self,
        robot: np.ndarray,
        entities: np.ndarray,
        mask: np.ndarray,
        reward: np.ndarray,
        terminated: bool,
        final: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
        value: np.ndarray | None = None,
    ) -> None:
        """Append one episode: states ``(T, ...)`` before each step and the rewards; ``terminated`` if its
        last step ended it, else ``final`` (robot, entities, mask after the last step) to bootstrap from;
        ``value``: ``(T,)`` targets to store with the steps (NaN where not given)."""
        steps = len(reward)
        if steps == 0:
            return
        value = np.full(steps, np.nan, np.float32) if value is None else np.asarray(value, np.float32)
        done = np.arange(steps) == steps - 1 if terminated else np.zeros(steps, bool)
        sampled = np.ones(steps, bool)
        if not terminated:
            if final is None:
                raise ValueError("a truncated episode needs the state after its last step")
            robot, entities, mask = (
                np.concatenate([a, b[None]]) for a, b in zip((robot, entities, mask), final, strict=True)
            )
            reward, done, sampled = np.append(reward, 0.0), np.append(done, True), np.append(sampled, False)
            value = np.append(value, np.float32(np.nan))
        rows_in = len(reward)
        if rows_in > self.capacity:  # keep its tail: the ring holds no more
            cut = slice(rows_in - self.capacity, None)
            robot, entities, mask, reward, done, sampled, value = (
                a[cut] for a in (robot, entities, mask, reward, done, sampled, value)
            )
            rows_in = self.capacity
        rows = (self.head + np.arange(rows_in)) % self.capacity
        self.robot[rows], self.entities[rows], self.mask[rows] = robot, entities, mask
        self.reward[rows], self.done[rows], self.sampled[rows] = reward, done, sampled
        self.value[rows] = value
        self.head = int((self.head + rows_in) % self.capacity)
        self.size = min(self.size + rows_in, self.capacity)

    @property
    def transitions(self) -> int:
        """Rows that can be sampled."""
        return int(self.sampled[: self.size].sum())

    def sample(self, rng: np.random.Generator, batch_size: int, discount: float, steps: int = 1) -> Batch:
        """Uniform transitions (with replacement), each with the discounted sum of its next ``steps``
        rewards, cut at its episode's end (a terminal row's reward is the last summed; a timeout's
        bootstrap row is bootstrapped from). A terminal sample's next state is a placeholder."""
        candidates = np.flatnonzero(self.sampled[: self.size])
        rows = candidates[rng.integers(len(candidates), size=batch_size)]
        reward = np.zeros(batch_size, np.float32)
        scale = np.ones(batch_size, np.float32)
        going, done = np.ones(batch_size, bool), np.zeros(batch_size, bool)
        after = (rows + steps) % self.capacity
        for k in range(steps):
            row = (rows + k) % self.capacity
            bootstrap_row = going & ~self.sampled[row]  # a timeout's final state: bootstrap from it
            after[bootstrap_row], going = row[bootstrap_row], going & ~bootstrap_row
            reward += np.where(going, scale * self.reward[row], np.float32(0))
            ended = going & self.done[row]
            done, going = done | ended, going & ~ended
            scale = np.where(going, scale * np.float32(discount), scale)
        return Batch(
            self.robot[rows],
            self.entities[rows],
            self.mask[rows],
            reward,
            done,
            self.robot[after],
            self.entities[after],
            self.mask[after],
            scale,
            self.value[rows],
        )

    def save(self, path: Path) -> None:
        """Write the memory atomically (uncompressed: it is mostly floats, and reloads fast)."""
        with atomic_path(path) as tmp, tmp.open("wb") as out:
            cursor = np.array([self.head, self.size])
            np.savez(out, robot=self.robot, entities=self.entities, mask=self.mask, reward=self.reward,
                     done=self.done, sampled=self.sampled, value=self.value, cursor=cursor)  # fmt: skip

    @classmethod
    def load(cls, path: Path) -> ReplayMemory:
        with np.load(path) as saved:
            robot, entities = saved["robot"], saved["entities"]
            memory = cls(len(robot), robot.shape[1], entities.shape[1], entities.shape[2])
            memory.robot[:], memory.entities[:], memory.mask[:] = robot, entities, saved["mask"]
            memory.reward[:], memory.done[:], memory.sampled[:] = (
                saved["reward"],
                saved["done"],
                saved["sampled"],
            )
            if "value" in saved:  # memories saved before stored targets hold none
                memory.value[:] = saved["value"]
            memory.head, memory.size = (int(v) for v in saved["cursor"])
        return memory
