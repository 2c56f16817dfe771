"""Where a frozen dataset lies, as a small picklable value that every worker process can open."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.frozen.dataset import Dataset

SEALED = ("test", "unseen", "reserved")
"""The splits no training or selection may read (``reserved``: a left-out city's): ``hmp train`` never
opens them, and :func:`hmp.reproduce.reproduce` opens them only after every network is shipped (frozen)."""


@dataclass(frozen=True)
class DataSpec:
    """Shard folders and an optional splits table: what :class:`pipeline.frozen.dataset.Dataset` opens."""

    shards: tuple[Path, ...]
    splits: Path | None = None
    sealed: tuple[str, ...] = ()
    """Splits the opened dataset refuses to list or read
    (:class:`~pipeline.frozen.dataset.Dataset`'s ``sealed``)."""

    def open(self) -> Dataset:
        return Dataset(list(self.shards), splits=self.splits, sealed=self.sealed)
