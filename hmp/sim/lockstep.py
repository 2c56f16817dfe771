"""Lockstep environments: one worker runs N episodes side by side, their look-aheads valued in one pass.

Each episode runs in a thread of its own with its own env; where its policy asks for the values of a
state's candidates, the thread waits until every other episode in flight is waiting too (or has finished),
and the last to arrive values them all in one call of the policy's ``many`` (the network's in
:class:`hmp.learning.inference.CandidateValues`). The simulator stays per environment; only the values are
batched, which is what a GPU needs and what a CPU (whose forward pass is already within 1.3–1.5× of its
float32 floor, bench/RESULTS.md) gains nothing from.

If each scene's values equal those of its own call bit for bit (the network's do), an episode does not
depend on which others share its batches: lockstep runs give the episodes of one at a time, in any order.
A policy takes part through :class:`Lockstep` (the learning layer's ``ValuePolicy`` does).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Protocol, TypeVar, cast, runtime_checkable

import numpy as np

from hmp.sim.controllers import Policy
from hmp.sim.env import CrowdNavEnv

Item = TypeVar("Item")
Result = TypeVar("Result")


class ManyValues(Protocol):
    """Values of several scenes' candidates in one call, each as its own call would give them."""

    def many(self, scenes: Sequence[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]: ...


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

    def __init__(self, values: ManyValues, start_thread: Callable[[], None] = lambda: None):
        self.values = values
        self.start_thread = start_thread
        """What every thread of :func:`run_lockstep` runs first: a batch's pass runs on whichever thread
        fills it, so the learning layer fixes torch's threads there."""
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


@runtime_checkable
class Lockstep(Protocol):
    """A policy that lockstep episodes can share: :meth:`lockstep` gives the policy they run, its values
    going through one :class:`BatchedValue`, or None where this policy cannot (it explores with a
    generator of its own, say)."""

    def lockstep(self) -> tuple[Policy, BatchedValue] | None: ...


def shared_policy(policy: Policy) -> tuple[Policy, BatchedValue] | None:
    """``policy.lockstep()`` for a :class:`Lockstep` policy, None for any other (a baseline)."""
    return policy.lockstep() if isinstance(policy, Lockstep) else None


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
        value.start_thread()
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
