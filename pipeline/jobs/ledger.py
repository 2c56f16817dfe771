"""The per-city record of which work items are done, with which settings, and which failed and why.

One SQLite file per city (``data/<city>/ledger.sqlite``): transactions make every update atomic, a killed
run loses at most the items it had not yet recorded, and ``status`` can read it while a run goes on.
Only the coordinating process writes it; workers return their results to it.
"""

from __future__ import annotations

import json
import sqlite3
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

DONE = "done"
FAILED = "failed"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS items (
    stage       TEXT NOT NULL,
    item        TEXT NOT NULL,
    fingerprint TEXT NOT NULL,
    status      TEXT NOT NULL CHECK (status IN ('done', 'failed')),
    outputs     TEXT NOT NULL DEFAULT '[]',
    inputs      TEXT NOT NULL DEFAULT '',
    reason      TEXT NOT NULL DEFAULT '',
    attempts    INTEGER NOT NULL DEFAULT 1,
    seconds     REAL NOT NULL DEFAULT 0,
    updated_s   REAL NOT NULL,
    PRIMARY KEY (stage, item)
) WITHOUT ROWID;
"""


_ADDED_COLUMNS = {"inputs": "TEXT NOT NULL DEFAULT ''", "seconds": "REAL NOT NULL DEFAULT 0"}
"""Columns added after the first schema, with their definitions."""


@dataclass(frozen=True)
class DoneItem:
    """A finished work item: its outputs, and a digest of the inputs it was made from."""

    outputs: list[str]
    inputs: str


@dataclass(frozen=True)
class Failure:
    """A work item that failed, and why."""

    item: str
    reason: str
    attempts: int


class Ledger:
    """Done and failed work items of one city, per stage."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(path, isolation_level=None, timeout=30)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(_SCHEMA)
        columns = {row[1] for row in self._db.execute("PRAGMA table_info(items)")}
        for column, definition in _ADDED_COLUMNS.items():
            if column not in columns:  # a ledger written by an earlier version
                self._db.execute(f"ALTER TABLE items ADD COLUMN {column} {definition}")

    def close(self) -> None:
        """Close the database."""
        self._db.close()

    def done(self, stage: str, fingerprint: str) -> dict[str, list[str]]:
        """Items of ``stage`` done with ``fingerprint``, each with the output files it recorded."""
        return {item: done.outputs for item, done in self.done_items(stage, fingerprint).items()}

    def done_items(self, stage: str, fingerprint: str) -> dict[str, DoneItem]:
        """Items of ``stage`` done with ``fingerprint``, with their outputs and the digest of their inputs."""
        rows = self._db.execute(
            "SELECT item, outputs, inputs FROM items WHERE stage = ? AND status = ? AND fingerprint = ?",
            (stage, DONE, fingerprint),
        )
        return {item: DoneItem(json.loads(outputs), inputs) for item, outputs, inputs in rows}

    def failures(self, stage: str, fingerprint: str) -> list[Failure]:
        """Items of ``stage`` whose last attempt with ``fingerprint`` failed."""
        rows = self._db.execute(
            "SELECT item, reason, attempts FROM items WHERE stage = ? AND status = ? AND fingerprint = ? "
            "ORDER BY item",
            (stage, FAILED, fingerprint),
        )
        return [Failure(*row) for row in rows]

    def record_done(
        self,
        stage: str,
        item: str,
        fingerprint: str,
        outputs: list[str],
        inputs: str = "",
        seconds: float = 0.0,
    ) -> None:
        """Record that ``item`` finished and wrote ``outputs``; ``inputs`` digests what it was made from,
        ``seconds`` is how long it took (the cost model of ``python -m pipeline plan``)."""
        self._db.execute(
            "INSERT OR REPLACE INTO items (stage, item, fingerprint, status, outputs, inputs, reason, "
            "attempts, seconds, updated_s) VALUES (?, ?, ?, ?, ?, ?, '', 1, ?, ?)",
            (stage, item, fingerprint, DONE, json.dumps(outputs), inputs, seconds, time.time()),
        )

    def item_costs(self) -> dict[str, list[tuple[float, list[str]]]]:
        """Per stage, the seconds and outputs of every done item (for measuring costs)."""
        costs: dict[str, list[tuple[float, list[str]]]] = {}
        rows = self._db.execute("SELECT stage, seconds, outputs FROM items WHERE status = ?", (DONE,))
        for stage, seconds, outputs in rows:
            costs.setdefault(stage, []).append((seconds, json.loads(outputs)))
        return costs

    def record_failure(self, stage: str, item: str, fingerprint: str, reason: str) -> None:
        """Record that ``item`` failed; consecutive failures with the same settings are counted. The outputs
        of its last success stay listed: they are still on disk, and must be found if settings change."""
        self._db.execute(
            "INSERT INTO items (stage, item, fingerprint, status, reason, attempts, updated_s) "
            "VALUES (?, ?, ?, 'failed', ?, 1, ?) ON CONFLICT (stage, item) DO UPDATE SET "
            "attempts = CASE WHEN status = 'failed' AND fingerprint = excluded.fingerprint "
            "THEN attempts + 1 ELSE 1 END, status = 'failed', fingerprint = excluded.fingerprint, "
            "reason = excluded.reason, updated_s = excluded.updated_s",
            (stage, item, fingerprint, reason, time.time()),
        )

    def outputs_of_other_settings(self, stage: str, fingerprint: str) -> list[list[str]]:
        """Per item of ``stage`` recorded with another fingerprint than ``fingerprint``, its outputs (as the
        stage returned them, seal first): what a settings change leaves on disk that no longer matches."""
        rows = self._db.execute(
            "SELECT outputs FROM items WHERE stage = ? AND fingerprint != ? ORDER BY item",
            (stage, fingerprint),
        )
        return [json.loads(outputs) for (outputs,) in rows]

    def outputs_of(self, fingerprints: Mapping[str, str]) -> set[str]:
        """Every output recorded by an item of a stage in ``fingerprints`` with that stage's fingerprint."""
        current: set[str] = set()
        for stage, fingerprint in fingerprints.items():
            rows = self._db.execute(
                "SELECT outputs FROM items WHERE stage = ? AND fingerprint = ?", (stage, fingerprint)
            )
            for (outputs,) in rows:
                current.update(json.loads(outputs))
        return current

    def forget_other_settings(self, stage: str, fingerprint: str) -> None:
        """Drop the records of ``stage`` made with another fingerprint than ``fingerprint``."""
        self._db.execute("DELETE FROM items WHERE stage = ? AND fingerprint != ?", (stage, fingerprint))

    def forget(self, stage: str) -> None:
        """Drop every record of ``stage`` (``--force``)."""
        self._db.execute("DELETE FROM items WHERE stage = ?", (stage,))
