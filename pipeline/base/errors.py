"""One error hierarchy for the pipeline: every failure a user can cause or meet has a specific type."""

from __future__ import annotations

import errno
import shutil
import sqlite3
from pathlib import Path


class PipelineError(Exception):
    """Base of every error the pipeline raises on purpose."""


class SettingsError(PipelineError):
    """A settings file is malformed; the message names the file, the key, the value and what is allowed."""

    def __init__(self, path: str, key: str, message: str) -> None:
        self.path = path
        self.key = key
        super().__init__(f"{path}: [{key}] {message}")


class RecipeError(SettingsError):
    """A city recipe is malformed."""


class TileFetchError(PipelineError):
    """A tile could not be fetched after every retry; the message names the URL and the last reason."""

    def __init__(self, url: str, reason: str, attempts: int) -> None:
        self.url = url
        self.reason = reason
        self.attempts = attempts
        super().__init__(f"tile {url} failed after {attempts} attempt(s): {reason}")


class StageError(PipelineError):
    """A stage cannot run, for example because the stage it reads from has not produced its outputs."""


class TileServerError(PipelineError):
    """The embedded tile server cannot load its extract or render what was asked."""


class ClassificationError(PipelineError):
    """A map image cannot be classified with the palette, e.g. because none of its colours is in it."""


class DatasetError(PipelineError):
    """A dataset on disk is incomplete or was modified after it was frozen."""


class ExtractDownloadError(PipelineError):
    """An OSM extract could not be obtained: the server refused, the network failed, or a file is missing."""


class ExtractHashMismatch(ExtractDownloadError):
    """An extract's bytes are not the ones its sha256 names; the message says where they came from."""

    def __init__(self, source: str, expected: str, actual: str) -> None:
        self.source = source
        self.expected = expected
        self.actual = actual
        super().__init__(
            f"{source}: sha256 is {actual}, expected {expected}; the file is not the one named "
            "(or it changed upstream: check the URL and the recipe's tiles.osm_sha256)"
        )


class FolderBusyError(PipelineError):
    """A folder that another process is writing (its lock is held): the second writer is refused at once."""


class DiskFullError(PipelineError):
    """The disk filled up during a run, or the user's quota on it did. The run stops rather than charge every
    item after it with a failure that is not its own; what was done is kept, and the next run, with space,
    does the rest."""

    def __init__(self, path: str, free_bytes: int, consequence: str, quota: bool = False) -> None:
        self.path = path
        self.free_bytes = free_bytes
        self.quota = quota
        full = "disk quota exceeded for" if quota else "no space left on device for"
        free = "" if quota else f" ({_size(free_bytes)} free)"  # under a quota, free space misleads
        super().__init__(f"{full} {path}{free}: {consequence}")


def _size(n_bytes: int) -> str:
    """``40 kB``, ``2.6 MB``, ``120.3 GB``: decimal units, as ``df -H`` prints them."""
    if n_bytes < 1e6:
        return f"{n_bytes / 1e3:.0f} kB"
    return f"{n_bytes / 1e6:.1f} MB" if n_bytes < 1e9 else f"{n_bytes / 1e9:.1f} GB"


def disk_full(exc: BaseException | None) -> int | None:
    """Whether ``exc``, or an exception it was raised from or while handling, says the disk is full, as the
    errno that says it: ENOSPC from any write (Python's or pyarrow's) or SQLite's SQLITE_FULL from the
    ledger; EDQUOT where a quota, not the disk, is full (the disk's free space then misleads). None if not."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return exc.errno
        if isinstance(exc, sqlite3.OperationalError) and exc.sqlite_errorcode == sqlite3.SQLITE_FULL:
            return errno.ENOSPC
        exc = exc.__cause__ or exc.__context__
    return None


def free_bytes(path: Path) -> int:
    """Free space on the disk that holds ``path`` (or its nearest existing folder)."""
    while not path.exists() and path != path.parent:
        path = path.parent
    return shutil.disk_usage(path).free
