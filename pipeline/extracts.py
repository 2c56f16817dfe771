"""OSM extracts named by URL and sha256: downloaded once into a cache, verified, resumable, or taken offline.

A recipe may name its extract as ``tiles.osm = "https://…/country-latest.osm.pbf"`` with
``tiles.osm_sha256``; :func:`fetch_extract` turns that into a local file:

- **Cache.** ``<HMP_CACHE_DIR or ~/.cache/hmp-drl>/osm/<sha256>.osm.pbf``. A file there whose sha256 matches
  is used without any network. A verified file is re-hashed only when its size or mtime changes (a small
  ``<sha256>.verified.json`` stamp beside it), so loading a recipe stays fast for a multi-GB country.
- **Download.** One ``requests`` session with the project's User-Agent streams into
  ``<sha256>.osm.pbf.partial`` in the cache folder. A partial left by an interrupted run is resumed with an
  HTTP ``Range`` request (a server that ignores it answers 200 and the download starts over); connection
  errors, timeouts, 408/429/5xx are retried with exponential back-off. Only when the whole file's sha256
  matches is it renamed into place; a mismatch deletes the partial and raises :class:`ExtractHashMismatch`.
- **Offline.** ``HMP_OSM_FILE=/path/to/file.osm.pbf`` makes every URL-named extract resolve to that file
  instead: no cache, no network. It is still checked against the sha256 and refused if it differs. Copying
  the file into the cache under its hash (``osm/<sha256>.osm.pbf``) works too, and lasts.

Two processes fetching the same extract take turns on a lock file (``<sha256>.lock``): the second finds the
first one's download in the cache.
"""

from __future__ import annotations

import fcntl
import json
import os
import random
import re
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import urlparse

import requests
from tqdm import tqdm

from pipeline.errors import ExtractDownloadError, ExtractHashMismatch
from pipeline.jobs import atomic
from pipeline.jobs.atomic import file_sha256
from pipeline.tiles.client import RETRY_STATUSES, USER_AGENT, _retry_after_s

OVERRIDE_ENV = "HMP_OSM_FILE"
CACHE_ENV = "HMP_CACHE_DIR"
SUFFIX = ".osm.pbf"
CHUNK_BYTES = 1 << 16
TIMEOUTS_S = (10.0, 60.0)
"""Connect and read timeouts per request; a read timeout mid-body is retried from where it stopped."""
MAX_BACKOFF_S = 60.0
_CONTENT_RANGE = re.compile(r"bytes (\d+)-(\d+)/(\d+|\*)")
_TOTAL_ONLY = re.compile(r"bytes \*/(\d+)")
_SHA256 = re.compile(r"[0-9a-f]{64}")


class _Retry(Exception):
    """A transfer that may succeed if tried again, with the server's requested wait if it gave one."""

    def __init__(self, reason: str, wait_s: float | None = None) -> None:
        super().__init__(reason)
        self.wait_s = wait_s


def default_cache_dir() -> Path:
    """``$HMP_CACHE_DIR/osm`` or ``~/.cache/hmp-drl/osm``, read at call time so tests can move it."""
    return Path(os.environ.get(CACHE_ENV, Path.home() / ".cache" / "hmp-drl")) / "osm"


def is_sha256(value: str) -> bool:
    """Whether ``value`` is a sha256 hex digest (64 hex digits, either case)."""
    return _SHA256.fullmatch(value.lower()) is not None


def fetch_extract(
    url: str,
    sha256: str,
    cache_dir: Path | None = None,
    *,
    retries: int = 5,
    backoff_s: float = 1.0,
    progress: bool = True,
) -> Path:
    """The local file holding the extract at ``url`` whose sha256 is ``sha256``: override, cache or download.

    ``cache_dir`` defaults to :func:`default_cache_dir`. Raises :class:`ExtractHashMismatch` when the bytes
    differ from ``sha256`` and :class:`ExtractDownloadError` when they cannot be had at all.
    """
    if not is_sha256(sha256):
        raise ValueError(f"{sha256!r} is not a sha256 hex digest")
    sha256 = sha256.lower()
    cache = cache_dir if cache_dir is not None else default_cache_dir()
    override = os.environ.get(OVERRIDE_ENV)
    if override:
        return _offline_file(Path(override).expanduser(), sha256, cache)
    cache.mkdir(parents=True, exist_ok=True)
    target = cache / f"{sha256}{SUFFIX}"
    with _exclusive(cache / f"{sha256}.lock"):
        if not _cached(target, sha256, cache):
            _download_verified(url, sha256, target, retries, backoff_s, progress)
            _stamp(target, sha256, cache)
    return target


def _cached(target: Path, sha256: str, cache: Path) -> bool:
    """Whether the cache holds the extract; a damaged copy (disk trouble, a hand edit) is removed."""
    if not target.is_file():
        return False
    try:
        _verify(target, sha256, cache, str(target))
    except ExtractHashMismatch:
        target.unlink()
        return False
    return True


def _download_verified(
    url: str, sha256: str, target: Path, retries: int, backoff_s: float, progress: bool
) -> None:
    """Download (or resume) into ``target``'s partial and rename it into place only if its hash matches."""
    partial = target.with_name(target.name + atomic.PARTIAL_SUFFIX)
    _download(url, partial, retries, backoff_s, progress, target)
    actual = file_sha256(partial)
    if actual != sha256:
        partial.unlink()
        raise ExtractHashMismatch(f"downloaded from {url}", sha256, actual)
    with open(partial, "rb") as handle:  # on disk before it is renamed and stamped as verified
        os.fsync(handle.fileno())
    os.replace(partial, target)


def _offline_file(path: Path, sha256: str, cache: Path) -> Path:
    """The file that ``HMP_OSM_FILE`` names, once its bytes are known to be the recipe's."""
    if not path.is_file():
        raise ExtractDownloadError(f"{OVERRIDE_ENV}={path}: no such file")
    cache.mkdir(parents=True, exist_ok=True)
    _verify(path, sha256, cache, f"{OVERRIDE_ENV}={path}")
    return path.resolve()


def _verify(path: Path, sha256: str, cache: Path, source: str) -> None:
    """Hash ``path`` unless a stamp says it is unchanged since it last matched; raise on a mismatch."""
    if _stamp_record(path) == _read_stamp(cache, sha256):
        return
    actual = file_sha256(path)
    if actual != sha256:
        raise ExtractHashMismatch(source, sha256, actual)
    _stamp(path, sha256, cache)


def _stamp_record(path: Path) -> dict[str, object]:
    """What must stay the same for a verified file to need no new hash."""
    stat = path.stat()
    return {"path": str(path.resolve()), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns}


def _read_stamp(cache: Path, sha256: str) -> dict[str, object] | None:
    try:
        return json.loads((cache / f"{sha256}.verified.json").read_text())
    except (OSError, ValueError):
        return None


def _stamp(path: Path, sha256: str, cache: Path) -> None:
    """Remember that ``path`` as it is now has the sha256 ``sha256``."""
    atomic.write_json(cache / f"{sha256}.verified.json", _stamp_record(path), fsync=False)


@contextmanager
def _exclusive(lock_path: Path) -> Iterator[None]:
    """Hold an exclusive lock on ``lock_path`` (released when the file closes, even if the process dies)."""
    with open(lock_path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        yield


def _download(url: str, partial: Path, retries: int, backoff_s: float, progress: bool, target: Path) -> None:
    """Bring ``partial`` to the whole body of ``url``, resuming what is there; retry what may pass."""
    reason = "no attempt made"
    with requests.Session() as session:
        session.headers["User-Agent"] = USER_AGENT
        for attempt in range(retries + 1):
            wait_s: float | None = None
            try:
                _transfer(session, url, partial, progress)
                return
            except _Retry as exc:
                reason, wait_s = str(exc), exc.wait_s
            except requests.Timeout as exc:
                reason = f"timed out ({exc.__class__.__name__})"
            except (requests.ConnectionError, requests.exceptions.ChunkedEncodingError) as exc:
                reason = f"connection failed: {exc}"
            if attempt < retries:
                time.sleep(wait_s if wait_s is not None else _backoff_s(backoff_s, attempt))
    kept = f"; {partial.stat().st_size} bytes kept in {partial} to resume from" if partial.exists() else ""
    raise ExtractDownloadError(
        f"{url}: download failed after {retries + 1} attempt(s): {reason}{kept}. "
        f"Offline? Set {OVERRIDE_ENV}=/path/to/the/file{SUFFIX}, or copy the file to {target}"
    )


def _transfer(session: requests.Session, url: str, partial: Path, progress: bool) -> None:
    """One request: append to ``partial`` from its length (206), or rewrite it from the start (200)."""
    offset = partial.stat().st_size if partial.exists() else 0
    headers = {"Range": f"bytes={offset}-"} if offset else {}
    with session.get(url, headers=headers, stream=True, timeout=TIMEOUTS_S) as response:
        status = response.status_code
        if status == 416:
            _range_not_satisfiable(response, partial, offset)
            return
        if status in RETRY_STATUSES:
            raise _Retry(f"HTTP {status}", _retry_after_s(response))
        if status == 206:
            start, total = _content_range(response)
            if start != offset:
                partial.unlink()
                raise _Retry(f"asked for bytes from {offset}, got them from {start}; starting over", 0.0)
        elif status == 200:
            offset, total = 0, _int_or_none(response.headers.get("Content-Length"))
        else:
            raise ExtractDownloadError(f"{url}: HTTP {status} {response.reason} (not retried)")
        name = Path(urlparse(url).path).name or url
        with open(partial, "ab" if offset else "wb") as out, _bar(name, offset, total, progress) as bar:
            for chunk in response.iter_content(CHUNK_BYTES):
                out.write(chunk)
                bar.update(len(chunk))
    size = partial.stat().st_size
    if total is not None and size != total:
        raise _Retry(f"body ended at {size} of {total} bytes")


def _range_not_satisfiable(response: requests.Response, partial: Path, offset: int) -> None:
    """416: the partial is already whole (a run stopped before verifying it), or longer than the file."""
    match = _TOTAL_ONLY.fullmatch(response.headers.get("Content-Range", ""))
    if match and int(match.group(1)) == offset:
        return
    partial.unlink()
    raise _Retry(f"range from {offset} not satisfiable; starting over", 0.0)


def _content_range(response: requests.Response) -> tuple[int, int | None]:
    """The first byte and total length that a 206 announces."""
    match = _CONTENT_RANGE.fullmatch(response.headers.get("Content-Range", ""))
    if match is None:
        raise _Retry(f"206 with an unreadable Content-Range {response.headers.get('Content-Range')!r}")
    return int(match.group(1)), _int_or_none(match.group(3))


def _int_or_none(value: str | None) -> int | None:
    return int(value) if value is not None and value.isdigit() else None


def _bar(name: str, offset: int, total: int | None, progress: bool) -> tqdm:
    """A bytes progress bar, shown only when the size is known (else there is nothing to measure against)."""
    return tqdm(
        total=total,
        initial=offset,
        desc=name,
        unit="B",
        unit_scale=True,
        unit_divisor=1024,
        disable=not progress or total is None,
        leave=False,
    )


def _backoff_s(first_s: float, attempt: int) -> float:
    """Exponential back-off with jitter, capped."""
    return random.uniform(0.5, 1.0) * min(MAX_BACKOFF_S, first_s * 2**attempt)
