"""Where work items run: joblib on this machine's processes (loky), or a Dask cluster.

The backend is chosen per run (``--backend loky|dask``, ``--scheduler tcp://host:port``, or the
``HMP_BACKEND`` / ``HMP_SCHEDULER`` environment variables). With Dask and no scheduler address, a
``LocalCluster`` of ``jobs`` single-threaded worker processes lives for the run. Outputs are the same files
whatever the backend: every item is a pure function of its inputs and writes its own files. What workers
on other machines need is in docs/pipeline.md.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Generator, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, TypeVar

from joblib import Parallel, parallel_config

from pipeline.base import environment
from pipeline.base.errors import PipelineError

BACKENDS = ("loky", "dask")
T = TypeVar("T")


def _pool_failures() -> tuple[type[BaseException], ...]:
    """The exceptions by which a backend says a worker died under an item (not the item's own error)."""
    from concurrent.futures.process import BrokenProcessPool

    from joblib.externals.loky.process_executor import TerminatedWorkerError

    failures: list[type[BaseException]] = [TerminatedWorkerError, BrokenProcessPool]
    try:
        from distributed.scheduler import KilledWorker

        failures.append(KilledWorker)
    except ImportError:
        pass
    return tuple(failures)


POOL_FAILURES = _pool_failures()


@dataclass(frozen=True)
class Backend:
    """A run's parallel backend."""

    name: str = field(default_factory=environment.backend_name)
    """``loky`` (processes on this machine) or ``dask``; default ``HMP_BACKEND`` or loky."""
    scheduler: str | None = field(default_factory=environment.scheduler)
    """Address of an existing Dask scheduler (default ``HMP_SCHEDULER``); None starts a local cluster."""
    jobs: int = 0
    """Worker processes (0: one per core); with an existing cluster, its workers decide."""

    def __post_init__(self) -> None:
        if self.name not in BACKENDS:
            raise PipelineError(f"unknown backend {self.name!r}; backends are {', '.join(BACKENDS)}")
        if self.scheduler and self.name != "dask":
            raise PipelineError("a scheduler address needs the dask backend (--backend dask)")

    @property
    def workers(self) -> int:
        """How many items run at once."""
        return self.jobs or os.cpu_count() or 1


@contextmanager
def session(backend: Backend) -> Iterator[None]:
    """For Dask, connect to the scheduler (or start a local cluster) for the whole run."""
    if backend.name != "dask":
        yield
        return
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:
        raise PipelineError("the dask backend needs the [dask] extra: pip install -e '.[dask]'") from exc
    if backend.scheduler:
        try:
            client = Client(backend.scheduler, timeout=30)
        except OSError as exc:
            raise PipelineError(f"cannot reach the Dask scheduler at {backend.scheduler}: {exc}") from exc
        with client:
            yield
        return
    with (
        LocalCluster(
            n_workers=backend.workers, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster,
        Client(cluster),
    ):
        yield


WORKER_GROWTH_BYTES = 8 << 30
"""How far a loky worker may grow past its size after its first item before loky takes it for a leak and
replaces it (loky's default: 300 MB). Workers keep caches on purpose, an env per dataset and config with
its map, torch and a network, and a replaced worker rebuilds them; a worker that ran a baseline first and a
network next grew by more than 300 MB and was replaced with a warning on every evaluation."""


def _keeping_caches(function: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """Run one item in a loky worker with :data:`WORKER_GROWTH_BYTES` as its leak limit (loky has no
    setting for it: this is its module's constant, read in the worker after every item)."""
    from joblib.externals.loky import process_executor

    process_executor._MAX_MEMORY_LEAK_SIZE = WORKER_GROWTH_BYTES
    return function(*args, **kwargs)


def _end_with_parent() -> None:
    """A loky worker's initializer: a thread that ends the process within a second of its parent's end, so
    that a killed run leaves no workers (loky's wait out their idle timeout, minutes, holding their
    memory), those that never got an item included."""
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:  # a child whose parent ended is adopted by another process
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="end-with-parent", daemon=True).start()


Job = tuple[Callable[..., Any], tuple[Any, ...], dict[str, Any]]
"""A ``joblib.delayed`` call: function, arguments, keyword arguments."""


def parallel(backend: Backend, n_items: int) -> Callable[[Iterable[Job]], Generator[Any, None, None]]:
    """A runner of jobs that yields their results as they finish, in any order (closing the generator
    cancels the jobs not yet done)."""
    if n_items <= 1 or (backend.name == "loky" and backend.workers == 1):
        return Parallel(n_jobs=1, backend="sequential", return_as="generator_unordered")
    if backend.name == "dask":
        with parallel_config(backend="dask"):
            return Parallel(n_jobs=-1, return_as="generator_unordered")
    with parallel_config(backend="loky", initializer=_end_with_parent):
        runner = Parallel(n_jobs=min(backend.workers, n_items), return_as="generator_unordered")
    return lambda jobs: runner((_keeping_caches, (f, *args), kwargs) for f, args, kwargs in jobs)


class Isolated:
    """Runs functions one at a time in a worker process of their own: if one kills its process, only it
    fails (with one of :data:`POOL_FAILURES`), and the next gets a fresh process."""

    def __init__(self) -> None:
        self._executor: Any = None

    def run(self, function: Callable[..., T], *args: Any) -> T:
        from joblib.externals.loky import ProcessPoolExecutor

        if self._executor is None:
            self._executor = ProcessPoolExecutor(max_workers=1)
        try:
            return self._executor.submit(function, *args).result()
        except POOL_FAILURES:
            self.close()
            raise

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=False)
            self._executor = None
