"""The stage runner: resumable, fingerprinted, parallel execution of a city's stages.

A stage is a pure function over work items plus a thin :class:`Stage` wrapper that lists the items, names
the settings they depend on and writes each item's outputs atomically. The runner

- fingerprints each stage from its settings, its code version and its upstream fingerprints, so a changed
  setting redoes that stage and every stage after it;
- skips items the ledger records as done with the current fingerprint (and whose outputs still exist);
- removes, before any item runs, the outputs that a stage recorded with other settings, so that nothing
  can read a dataset that no longer matches its recipe (even when the rerun fails);
- runs the rest through joblib, records each result as it arrives, and keeps going past failures, which
  are recorded with their reason and retried on the next run;
- stops the run at a full disk, with one error saying where, rather than charge every item after it;
- sweeps temporaries that a killed run left behind, and refuses to run twice on one city at once.
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
from collections.abc import Collection, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from pipeline.base import atomic, backends
from pipeline.base.backends import Backend
from pipeline.base.errors import DiskFullError, StageError, disk_full, free_bytes
from pipeline.jobs.dispatch import ItemResult, run_items
from pipeline.jobs.ledger import Failure, Ledger
from pipeline.jobs.stage import CACHE, Stage, StageContext
from pipeline.recipe import Recipe


@dataclass(frozen=True)
class StageStatus:
    """Where one stage stands."""

    stage: str
    total: int | None
    """Work items now known (``None`` while the upstream stages have produced nothing)."""
    done: int
    failed: list[Failure]

    @property
    def pending(self) -> int | None:
        """Items neither done nor failed with the current settings."""
        return None if self.total is None else self.total - self.done - len(self.failed)


@dataclass
class StageReport:
    """What one stage did in one run."""

    stage: str
    skipped: int = 0
    completed: int = 0
    failed: list[Failure] = field(default_factory=list)


class _OutOfSpace(Exception):
    """An item could not write its outputs: the disk, or the quota, is full (raised to stop the run, never
    shown)."""

    def __init__(self, where: str, errno_: int) -> None:
        super().__init__(where)
        self.errno = errno_


def fingerprints(recipe: Recipe, stages: Sequence[Stage]) -> dict[str, str]:
    """Each stage's fingerprint: its name, code version, settings and its upstream's fingerprints, so that
    a changed setting changes the fingerprints of its stage and of every stage after it."""
    prints: dict[str, str] = {}
    for stage in stages:
        for up in stage.upstream:
            if up not in prints:
                raise StageError(f"stage {stage.name!r} needs {up!r}, which must come before it")
        blob = {
            "stage": stage.name,
            "version": stage.version,
            "settings": stage.settings(recipe),
            "upstream": {up: prints[up] for up in stage.upstream},
        }
        prints[stage.name] = hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()[:16]
    return prints


def _disk_full_stop(exc: Exception, reports: list[StageReport], city_dir: Path) -> DiskFullError | None:
    """The one error that stops a run at a full disk (or quota), saying where and what is kept; ``None``
    for any other failure."""
    full: int | None  # the errno that says the disk, or the quota, is full
    if isinstance(exc, _OutOfSpace):
        full, where = exc.errno, f"at {exc}"
    elif (full := disk_full(exc)) is not None:
        where = f"in stage {reports[-1].stage}" if reports else "before any stage ran"
    else:
        return None
    kept = sum(r.completed for r in reports)
    return DiskFullError(
        str(city_dir),
        free_bytes(city_dir),
        f"the run stopped {where}; {kept} item(s) done in this run are kept, free space and run again",
        quota=full == errno.EDQUOT,
    )


class Pipeline:
    """A city's ordered stages over its data folder: which to run, which items of each are pending, and
    what the ledger records of them. Running the items is :func:`pipeline.jobs.dispatch.run_items`'."""

    def __init__(self, recipe: Recipe, stages: Sequence[Stage], data_dir: Path) -> None:
        self.recipe = recipe
        self.stages = list(stages)
        self.by_name = {s.name: s for s in self.stages}
        self.city_dir = data_dir / recipe.name
        self.fingerprints = fingerprints(recipe, self.stages)

    def downstream_of(self, name: str) -> list[str]:
        """``name`` and every stage that depends on it, directly or not, in pipeline order."""
        affected = {name}
        for stage in self.stages:
            if affected.intersection(stage.upstream):
                affected.add(stage.name)
        return [s.name for s in self.stages if s.name in affected]

    def _check_names(self, names: Sequence[str]) -> None:
        unknown = [n for n in names if n not in self.by_name]
        if unknown:
            raise StageError(f"unknown stage(s) {', '.join(unknown)}; stages are {', '.join(self.by_name)}")

    def _context(self, ledger: Ledger, stage: Stage, ran: Collection[str] = ()) -> StageContext:
        """The stage's view of its upstream; ``ran`` are the stages this run has already been through (an
        upstream that ran and produced nothing gives this stage nothing to do, rather than an error)."""
        upstream = {}
        for up in stage.upstream:
            done = ledger.done(up, self.fingerprints[up])
            if not done and up not in ran:
                raise StageError(f"stage {stage.name!r} needs the outputs of {up!r}; run {up!r} first")
            upstream[up] = done
        return StageContext(self.recipe, self.city_dir, upstream)

    def run(
        self,
        stages: Sequence[str] | None = None,
        force: Sequence[str] = (),
        jobs: int | None = None,
        progress: bool = True,
        backend: Backend | None = None,
    ) -> list[StageReport]:
        """Run ``stages`` (default: all) in order; ``force`` redoes those stages and everything after them.

        ``backend`` says where items run (default: loky processes, ``jobs`` of them, all cores if None).
        """
        names = list(stages) if stages else list(self.by_name)
        self._check_names([*names, *force])
        forced = {n for f in force for n in self.downstream_of(f)}
        backend = backend or Backend(jobs=jobs or 0)
        reports: list[StageReport] = []
        ran: set[str] = set()
        try:
            with self._lock(), _open_ledger(self.city_dir) as ledger, backends.session(backend):
                # Every stage this run may redo, and those after it: a dataset whose stages ran with other
                # settings must not stay readable while, or because, this run fails.
                self._remove_outputs_of_other_settings(
                    ledger, {d for n in names for d in self.downstream_of(n)}
                )
                for stage in self.stages:
                    if stage.name not in names:
                        continue
                    if stage.name in forced:
                        ledger.forget(stage.name)
                    reports.append(StageReport(stage.name))
                    self._run_stage(ledger, stage, reports[-1], backend, progress, ran)
                    ran.add(stage.name)
        except Exception as exc:
            stopped = _disk_full_stop(exc, reports, self.city_dir)
            if stopped is None:
                raise
            raise stopped from exc
        return reports

    def _remove_outputs_of_other_settings(self, ledger: Ledger, names: Collection[str]) -> None:
        """Remove the files that ``names`` recorded with other fingerprints than today's, then their
        records. Summaries and each item's seal go first, so that a kill halfway leaves no readable
        remnant, and the records it keeps have this done again next run. Files that an item recorded with
        today's settings, and the cache, are never touched."""
        stale = {
            stage.name: ledger.outputs_of_other_settings(stage.name, self.fingerprints[stage.name])
            for stage in self.stages
            if stage.name in names
        }
        if not any(stale.values()):
            return
        current = ledger.outputs_of(self.fingerprints)
        for stage in self.stages:
            if not stale.get(stage.name):
                continue
            files = [f"{stage.name}/{name}" for name in stage.summary_files]
            files += [out for outputs in stale[stage.name] for out in outputs if out not in current]
            for relative in files:
                if _is_removable(relative):
                    (self.city_dir / relative).unlink(missing_ok=True)
            ledger.forget_other_settings(stage.name, self.fingerprints[stage.name])

    def _run_stage(
        self,
        ledger: Ledger,
        stage: Stage,
        report: StageReport,
        backend: Backend,
        progress: bool,
        ran: set[str],
    ) -> None:
        fingerprint = self.fingerprints[stage.name]
        self._sweep(stage)
        ctx = dataclasses.replace(self._context(ledger, stage, ran), workers=backend.workers)
        items = stage.items(ctx)
        done = ledger.done_items(stage.name, fingerprint)
        pending = {}
        for item, payload in items.items():
            record = done.get(item)
            if (
                record is not None
                and record.inputs == inputs_digest(payload)
                and all((self.city_dir / out).exists() for out in record.outputs)
            ):
                report.skipped += 1
            else:
                pending[item] = payload
        if pending:
            self._run_pending(ledger, stage, ctx, pending, report, backend, progress)
        report.failed = ledger.failures(stage.name, fingerprint)
        stage.finish(
            ctx, {item: out for item, out in ledger.done(stage.name, fingerprint).items() if item in items}
        )

    def _run_pending(
        self,
        ledger: Ledger,
        stage: Stage,
        ctx: StageContext,
        pending: dict[str, Any],
        report: StageReport,
        backend: Backend,
        progress: bool,
    ) -> None:
        """Run the pending items on workers, recording each result in the ledger as it arrives."""
        fingerprint = self.fingerprints[stage.name]
        bar = tqdm(total=len(pending), desc=f"{stage.name:>10}", unit="item", disable=not progress)

        def record(result: ItemResult) -> None:
            if result.disk_full is not None:  # stops the run; unrecorded, so the next run does the item
                raise _OutOfSpace(f"{stage.name} {result.item}", result.disk_full)
            if result.error is None:
                outputs = result.outputs or []
                digest = inputs_digest(pending[result.item])
                ledger.record_done(stage.name, result.item, fingerprint, outputs, digest, result.seconds)
                report.completed += 1
            else:
                ledger.record_failure(stage.name, result.item, fingerprint, result.error)
                bar.write(f"{stage.name}: {result.item} failed: {result.error}")
            bar.update()

        try:
            with stage.environment(ctx) as env:
                run_items(stage, ctx, env, pending, backend, record, bar.write)
        finally:
            self._sweep(stage)  # what dead or stopped workers left; none is writing now
            bar.close()

    def _sweep(self, stage: Stage) -> None:
        """Temporaries a killed run or a dead worker left in the stage's folder and in the city's cache."""
        atomic.sweep_partials(self.city_dir / stage.name)
        atomic.sweep_partials(self.city_dir / CACHE)

    def status(self) -> list[StageStatus]:
        """Done, failed and pending items of every stage with the current settings."""
        statuses = []
        with _open_ledger(self.city_dir) as ledger:
            for stage in self.stages:
                fingerprint = self.fingerprints[stage.name]
                try:
                    total: int | None = len(stage.items(self._context(ledger, stage)))
                except StageError:
                    total = None
                done = len(ledger.done(stage.name, fingerprint))
                statuses.append(
                    StageStatus(stage.name, total, done, ledger.failures(stage.name, fingerprint))
                )
        return statuses

    def _lock(self) -> AbstractContextManager[None]:
        """One run per city at a time; the OS releases the lock if the run is killed."""
        return atomic.exclusive(self.city_dir, "run")


@contextmanager
def _open_ledger(city_dir: Path) -> Iterator[Ledger]:
    ledger = Ledger(city_dir / "ledger.sqlite")
    try:
        yield ledger
    finally:
        ledger.close()


def inputs_digest(payload: Any) -> str:
    """A digest of an item's payload: an item made from other inputs (say, a summary over a grown set of
    maps) is redone even though the stage's settings did not change."""
    return "" if payload is None else hashlib.sha256(repr(payload).encode()).hexdigest()[:16]


def _is_removable(relative: str) -> bool:
    """Whether a recorded output may be removed: inside the city's folder, and not in its cache."""
    path = Path(relative)
    return not path.is_absolute() and ".." not in path.parts and path.parts[:1] != (CACHE,)
