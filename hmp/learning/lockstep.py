"""Lockstep environments: one worker runs N episodes side by side, their look-aheads valued in one pass.

Each episode runs in a thread of its own with its own env; where its policy asks for the values of a
state's candidates, the thread waits until every other episode in flight is waiting too (or has finished),
and the last to arrive values them all in one forward pass (:meth:`CandidateValues.many`). The simulator
stays per environment; only the network is batched, which is what a GPU needs and what a CPU (whose
forward pass is already within 1.24× of its float32 floor, bench/RESULTS.md) gains little from.

Each scene's values equal those of its own pass bit for bit, so an episode does not depend on which
others share its batches: lockstep collection gives today's episodes for the same seeds, in any order.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TypeVar, cast

import numpy as np
import torch

from hmp.learning.inference import CandidateValues
from hmp.learning.policy import ValuePolicy
from hmp.sim.env import CrowdNavEnv

Item = TypeVar("Item")
Result = TypeVar("Result")


@dataclass
class _Request:
    robot: np.ndarray
    entities: np.ndarray
    values: np.ndarray | None = None
    error: BaseException | None = field(default=None, repr=False)


class BatchedValue:
    """A value function shared by lockstep episodes: each call waits for the batch (module docstring).

    Only threads inside :meth:`lane` count: an episode enters it for its whole run, so that a batch is
    flushed as soon as every running episode waits on it."""

    def __init__(self, values: CandidateValues):
        self.values = values
        self._ready = threading.Condition()
        self._lanes = 0
        self._pending: list[_Request] = []
        self.batches = 0
        """Forward passes made (for benchmarks: scenes per pass = calls / batches)."""

    @contextmanager
    def lane(self) -> Iterator[None]:
        """An episode in flight: its calls join batches until it leaves."""
        with self._ready:
            self._lanes += 1
        try:
            yield
        finally:
            with self._ready:
                self._lanes -= 1
                self._flush_if_full()

    def __call__(self, robot: np.ndarray, entities: np.ndarray) -> np.ndarray:
        request = _Request(robot, entities)
        with self._ready:
            self._pending.append(request)
            self._flush_if_full()
            while request.values is None and request.error is None:
                self._ready.wait()
        if request.error is not None:
            raise request.error
        assert request.values is not None
        return request.values

    def _flush_if_full(self) -> None:
        """Value the pending scenes once every lane waits (the lock held)."""
        if not self._pending or len(self._pending) < self._lanes:
            return
        batch, self._pending = self._pending, []
        self.batches += 1
        try:
            for request, values in zip(batch, self.values.many([(r.robot, r.entities) for r in batch]),
                                       strict=True):  # fmt: skip
                request.values = values
        except BaseException as exc:  # every waiting episode fails with it, none hangs
            for request in batch:
                request.error = exc
        self._ready.notify_all()


def lockstep_policy(policy: object) -> tuple[ValuePolicy, BatchedValue] | None:
    """A greedy network policy for lockstep episodes to share, with the batches its values go through;
    None for any other policy (a baseline, or one that explores with a generator of its own)."""
    if not isinstance(policy, ValuePolicy) or policy.epsilon or not isinstance(policy.value, CandidateValues):
        return None
    batched = BatchedValue(policy.value)
    return ValuePolicy(batched, policy.gamma, exploration=policy.exploration), batched


def run_lockstep(
    run: Callable[[CrowdNavEnv, Item], Result],
    items: Sequence[Item],
    envs: Sequence[CrowdNavEnv],
    value: BatchedValue,
) -> list[Result]:
    """``run(env, item)`` for every item, ``len(envs)`` at a time in lockstep, each thread on its own env
    and inside a lane of ``value``; results in the items' order. The first error stops the taking of new
    items and is raised once the episodes in flight have ended."""
    results: list[Result | None] = [None] * len(items)
    queue = iter(enumerate(items))
    taking = threading.Lock()
    errors: list[BaseException] = []

    def worker(env: CrowdNavEnv) -> None:
        torch.set_num_threads(1)  # the batches' passes run on whichever thread fills them
        while True:
            with taking:
                nxt = None if errors else next(queue, None)
            if nxt is None:
                return
            index, item = nxt
            try:
                with value.lane():
                    results[index] = run(env, item)
            except BaseException as exc:
                errors.append(exc)
                return

    threads = [threading.Thread(target=worker, args=(env,), daemon=True) for env in envs[: len(items)]]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    if errors:
        raise errors[0]
    return cast(list[Result], results)
