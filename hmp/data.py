"""Where a frozen dataset lies, as a small picklable value that every worker process can open."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.frozen.dataset import Dataset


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
