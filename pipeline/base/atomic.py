"""Files on disk: atomic writes (a file is either absent or complete, whatever kills the process), and
the one sha256 of a file that every checksum in the project uses.

Every output is written to a hidden temporary name in its own directory and renamed into place
(``os.replace`` is atomic on POSIX). Temporaries left by a killed run match ``.*.partial`` and are swept by
:func:`sweep_partials` before a stage runs again.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import secrets
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from pipeline.base.errors import FolderBusyError

PARTIAL_SUFFIX = ".partial"
LOCK_FILE = ".lock"
"""The file whose lock says a folder has a writer: the one rule of every command that writes a folder."""


@contextmanager
def exclusive(folder: Path, writer: str) -> Iterator[None]:
    """Hold ``folder``'s write lock for the block: one writer per folder, a second refused at once with
    who holds it (``writer`` and its pid, written into the lock file). The OS lets go of the lock when its
    holder ends, killed or not."""
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / LOCK_FILE, "a+") as handle:  # not truncated before it is held: it names the holder
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            handle.seek(0)
            holder = handle.read().strip() or "process"
            raise FolderBusyError(f"another {holder} is already working on {folder}; refused") from exc
        handle.truncate(0)
        handle.write(f"{writer} (pid {os.getpid()})")
        handle.flush()
        yield


@contextmanager
def atomic_path(path: Path, *, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it to ``path``, on error remove it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}{PARTIAL_SUFFIX}")
    try:
        yield tmp
        if fsync:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes(path: Path, data: bytes, *, fsync: bool = True) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path, fsync=fsync) as tmp:
        tmp.write_bytes(data)


def link_or_copy(source: Path, path: Path) -> None:
    """Put ``source``'s bytes at ``path`` atomically: a hard link where the file system allows one (no byte
    is written twice, and as every output is replaced rather than rewritten, the link keeps what it was),
    else a copy."""
    with atomic_path(path) as tmp:
        try:
            os.link(source, tmp)
        except OSError:
            shutil.copyfile(source, tmp)


def write_json(path: Path, obj: Any, *, fsync: bool = True) -> None:
    """Write ``obj`` as stable, human-readable JSON (sorted keys, so reruns are byte-identical)."""
    write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode(), fsync=fsync)


def sweep_partials(root: Path) -> int:
    """Remove temporaries left under ``root`` by a killed run; return how many were removed."""
    if not root.exists():
        return 0
    removed = 0
    for tmp in root.rglob(f".*{PARTIAL_SUFFIX}"):
        tmp.unlink(missing_ok=True)
        removed += 1
    return removed


def file_sha256(path: Path) -> str:
    """sha256 of a file, read in blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
