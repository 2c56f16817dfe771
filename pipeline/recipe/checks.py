"""Checks that recipe tables make of their values, and the short forms their messages print numbers in."""

from __future__ import annotations

import re
from urllib.parse import urlparse

from pipeline.base.tables import InvalidSetting

KM = 1000.0
_SHA256 = re.compile(r"[0-9a-f]{64}")


def is_sha256(value: str) -> bool:
    """Whether ``value`` is a sha256 hex digest (64 hex digits, either case)."""
    return _SHA256.fullmatch(value.lower()) is not None


def is_http_url(value: str) -> bool:
    """Whether ``value`` is an http(s) URL with a host."""
    url = urlparse(value)
    return url.scheme in ("http", "https") and bool(url.netloc)


def require_host_and_port(key: str, value: str, url: str) -> None:
    """``url`` (``value`` as requested) names a host, and a port in 1..65535 if any: urllib refuses a bad
    port only when a request is made, item by item."""
    parsed = urlparse(url)
    if not parsed.hostname:
        raise InvalidSetting(key, f"{value!r} names no host")
    try:
        port = parsed.port
    except ValueError:
        port = 0
    if port == 0:
        raise InvalidSetting(key, f"{value!r}: the port must be a number in 1..65535")


def require_positive(settings: object, *keys: str) -> None:
    for key in keys:
        value = getattr(settings, key)
        if value <= 0:
            raise InvalidSetting(key, f"{value} must be positive")


def require_within(key: str, value: float, low: float, high: float) -> None:
    if not low <= value <= high:
        raise InvalidSetting(key, f"{value} is outside {low:g}..{high:g}")


def quantity(value: float) -> str:
    """A count for a message: exact while short, else two digits and a power of ten (``1.6e10``)."""
    if value < 100_000:
        return str(int(value))
    mantissa, _, exponent = f"{value:.2g}".partition("e")
    return f"{mantissa}e{int(exponent)}"


def metres(value: float) -> str:
    return f"{value / KM:.3g} km" if value >= KM else f"{value:.3g} m"


def size(n_bytes: float) -> str:
    """Bytes for a message, in MiB or GiB."""
    return f"{n_bytes / 2**30:.3g} GiB" if n_bytes >= 2**30 else f"{n_bytes / 2**20:.3g} MiB"
