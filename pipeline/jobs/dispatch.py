"""Running a stage's pending items on workers, past workers that die.

A worker that dies (killed, out of memory, a crash in native code) breaks the whole pool and every item in
it. What is left runs on a fresh pool; if that breaks too, the rest run one by one, each in a process of its
own, so that only an item that kills its own worker is charged. An item's own error never breaks a pool: it
comes back as a failed :class:`ItemResult`.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable, Generator, Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass
from typing import Any

from joblib import delayed

from pipeline.base import backends
from pipeline.base.backends import Backend
from pipeline.base.errors import disk_full
from pipeline.jobs.stage import Stage, StageContext

POOL_ATTEMPTS = 2
"""Worker pools tried for a stage's items before the ones left run one by one, each in its own process."""


@dataclass(frozen=True)
class ItemResult:
    item: str
    outputs: list[str] | None
    error: str | None
    seconds: float
    disk_full: int | None = None
    """The errno (ENOSPC or EDQUOT) of an error that says the disk, or the quota, is full: not the item's
    fault, so the run stops and it is not charged."""


def run_items(
    stage: Stage,
    ctx: StageContext,
    env: Any,
    pending: dict[str, Any],
    backend: Backend,
    record: Callable[[ItemResult], None],
    say: Callable[[str], None],
) -> None:
    """Run every pending item and hand each result to ``record`` as it arrives; ``say`` tells of a dead
    worker. An exception from ``record`` (a full disk) closes the results: nothing more is dispatched."""
    remaining = dict(pending)
    # Items need the recipe and the folders, not the upstream listing (which stage.items() has read): sent
    # with every task, 7 688 maps' listing cost 28 ms per item in the parent (bench/dispatch.py).
    worker_ctx = dataclasses.replace(ctx, upstream_done={})
    for _ in range(POOL_ATTEMPTS):
        tasks = [
            delayed(run_item)(stage, worker_ctx, env, item, payload) for item, payload in remaining.items()
        ]
        try:
            with _cancelling(backends.parallel(backend, len(remaining))(tasks)) as results:
                for result in results:
                    remaining.pop(result.item)
                    record(result)
            return
        except backends.POOL_FAILURES as exc:  # items' own errors never get here (run_item)
            say(f"{stage.name}: a worker died ({type(exc).__name__}); {len(remaining)} item(s) left")
    with closing(backends.Isolated()) as isolated:
        for item, payload in remaining.items():
            try:
                result = isolated.run(run_item, stage, worker_ctx, env, item, payload)
            except backends.POOL_FAILURES as exc:
                result = ItemResult(
                    item, None, f"its worker died while it ran ({type(exc).__name__}: {exc})", 0.0
                )
            record(result)


def run_item(stage: Stage, ctx: StageContext, env: Any, item: str, payload: Any) -> ItemResult:
    """Run one item in a worker; any exception becomes a recorded failure, never a lost item (or, for a
    full disk, a stop of the run)."""
    started = time.perf_counter()
    try:
        outputs = stage.run_item(ctx, env, item, payload)
    except Exception as exc:  # recorded with its reason and retried next run
        reason = f"{type(exc).__name__}: {exc}"
        return ItemResult(item, None, reason, time.perf_counter() - started, disk_full(exc))
    relative = [str(p.relative_to(ctx.city_dir)) for p in outputs]
    return ItemResult(item, relative, None, time.perf_counter() - started)


@contextmanager
def _cancelling(results: Generator[Any, None, None]) -> Iterator[Generator[Any, None, None]]:
    """Results of a backend that, when left early, are closed at once: the jobs not done are cancelled
    before the run goes on (or releases its lock), not when the generator is collected."""
    try:
        yield results
    finally:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # joblib warns that it cancelled them: that is the point
            results.close()
