"""The pipeline's HTTP: what the tile client and the extract download share, so both are equally polite.

A pooled session that names the project (User-Agent), which answers and transport failures are worth
another try, and one retry loop (:func:`retrying`) that waits the server's Retry-After if it sent one, else
exponential back-off with jitter, capped. The loop is the callers' one: what makes an answer worth another
try goes past status codes (a tile that does not decode, a download cut short that resumes from its last
byte), which urllib3's ``Retry`` cannot see.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from typing import TypeVar

import requests
from requests import Response, Session
from requests.adapters import HTTPAdapter

from pipeline import __version__

__all__ = [
    "MAX_RETRY_AFTER_S",
    "RETRY_STATUSES",
    "TRANSIENT_ERRORS",
    "USER_AGENT",
    "GaveUp",
    "Response",
    "Session",
    "TryAgain",
    "backoff_s",
    "retry_after_s",
    "retrying",
    "session",
    "transient_reason",
]

USER_AGENT = f"hmp-drl-pipeline/{__version__} (+https://github.com/hmp-drl; research dataset builder)"
RETRY_STATUSES = frozenset({408, 425, 429, 500, 502, 503, 504})
"""Answers that say "not now" rather than "no": timeouts, too many requests, server trouble."""
MAX_RETRY_AFTER_S = 60.0
TRANSIENT_ERRORS: tuple[type[Exception], ...] = (
    requests.Timeout,
    requests.ConnectionError,
    requests.exceptions.ChunkedEncodingError,
)
"""Transport failures worth another try: timeouts, refused or dropped connections, bodies cut short."""
T = TypeVar("T")


class TryAgain(Exception):
    """An attempt's outcome that may pass on another try; ``wait_s`` is the server's wish (Retry-After),
    ``None`` for the back-off."""

    def __init__(self, reason: str, wait_s: float | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.wait_s = wait_s


class GaveUp(Exception):
    """Every attempt failed; ``reason`` is the last one's."""

    def __init__(self, reason: str, attempts: int) -> None:
        super().__init__(f"{reason} after {attempts} attempt(s)")
        self.reason = reason
        self.attempts = attempts


def session(pool_size: int = 1) -> Session:
    """A session with the project's User-Agent that keeps up to ``pool_size`` connections per host open and
    retries nothing by itself (callers retry, with back-off, and say why)."""
    http = Session()
    http.headers["User-Agent"] = USER_AGENT
    adapter = HTTPAdapter(pool_connections=1, pool_maxsize=pool_size, max_retries=0)
    http.mount("http://", adapter)
    http.mount("https://", adapter)
    return http


def backoff_s(first_s: float, attempt: int, max_s: float) -> float:
    """Seconds to wait after failed attempt ``attempt`` (0-based): ``first_s`` doubling, capped at ``max_s``,
    times a random half to whole, so that many workers do not retry in lockstep."""
    return random.uniform(0.5, 1.0) * min(max_s, first_s * 2**attempt)


def retry_after_s(response: Response) -> float | None:
    """The server's Retry-After in seconds (numeric form), capped; ``None`` if absent or unparsable."""
    value = response.headers.get("Retry-After")
    try:
        return min(max(float(value), 0.0), MAX_RETRY_AFTER_S) if value is not None else None
    except ValueError:
        return None


def transient_reason(exc: Exception) -> str:
    """How a failure from :data:`TRANSIENT_ERRORS` reads in an error message."""
    if isinstance(exc, requests.Timeout):
        return f"timed out ({exc.__class__.__name__})"
    return f"connection failed: {exc}"


def retrying(attempt: Callable[[int], T], retries: int, first_s: float, max_s: float) -> T:
    """``attempt(n)`` (``n`` from 0) until it returns, at most ``retries`` times more: a :class:`TryAgain`
    or a transport failure (:data:`TRANSIENT_ERRORS`) is tried again after its wait; any other error passes
    through at once. Raises :class:`GaveUp` with the last reason."""
    reason = "no attempt made"
    for n in range(retries + 1):
        wait_s: float | None = None
        try:
            return attempt(n)
        except TryAgain as exc:
            reason, wait_s = exc.reason, exc.wait_s
        except TRANSIENT_ERRORS as exc:
            reason = transient_reason(exc)
        if n < retries:
            time.sleep(wait_s if wait_s is not None else backoff_s(first_s, n, max_s))
    raise GaveUp(reason, retries + 1)
