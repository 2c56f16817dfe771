"""Torch's intra-op threads, set here alone: each thread of work fixes its count once, where its work starts.

Episodes run one per core, in worker processes and in the threads of lockstep episodes, so whatever runs
them computes on one thread: a second OpenMP thread on a busy core makes a 3 ms forward pass take ~100 ms.
The learner of Algorithm 1 optimises on as many threads as there are workers while they wait, or on one
beside them where they collect while it learns (:meth:`hmp.learning.train.Run.learner_threads`). torch
keeps the count per thread (OpenMP's and MKL's settings are the calling thread's), so episodes that a
learner's process runs itself (a serial backend, a round of one work item) run on a thread of their own
(:func:`on_episode_thread`), and the learner's count stays as it was: no one sets a count back.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import ParamSpec, TypeVar

import torch

EPISODE_THREADS = 1
"""Threads a worker that runs episodes computes on: the workers are the parallelism."""

P = ParamSpec("P")
T = TypeVar("T")

_this_thread = threading.local()
"""``count``: what :func:`fix_threads` fixed the calling thread's count to, if it did."""


def fix_threads(count: int) -> None:
    """Make the calling thread compute on ``count`` threads from now on: the one call of
    ``torch.set_num_threads`` (none where this thread already does)."""
    if getattr(_this_thread, "count", None) == count:
        return
    torch.set_num_threads(count)
    # torch gives a thread the count last set in the process when it first computes: asking for the count
    # makes that happen now, and a count another thread set in between is replaced by this one.
    if torch.get_num_threads() != count:
        torch.set_num_threads(count)
    _this_thread.count = count


def start_episode_worker() -> None:
    """Where a worker (a process, or a thread of lockstep episodes) starts running episodes: one thread."""
    fix_threads(EPISODE_THREADS)


def episode_thread() -> ThreadPoolExecutor:
    """A thread of its own, on one torch thread, for episodes a learner's process runs beside it."""
    return ThreadPoolExecutor(1, thread_name_prefix="episodes", initializer=start_episode_worker)


def on_episode_thread(work: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> T:
    """``work(*args, **kwargs)``, which may run episodes in this process, without changing this thread's
    count: here if this thread computes on one thread already, else on an :func:`episode_thread` (an
    interrupt then waits for the work in this process to end: a round's or a chunk's episodes)."""
    if getattr(_this_thread, "count", None) == EPISODE_THREADS:
        return work(*args, **kwargs)
    with episode_thread() as pool:
        return pool.submit(work, *args, **kwargs).result()
