"""The environment variables the pipeline honours, one function each, read when called (never at import).

- ``HMP_CACHE_DIR``: caches (colour tables, downloaded extracts, tile-server stores); ``~/.cache/hmp-drl``.
- ``HMP_DATA_DIR``: where ``python -m pipeline`` writes each city's outputs; ``data``.
- ``HMP_CARTO_DIR``: state of the openstreetmap-carto stack; ``/var/lib/hmp-drl-carto``.
- ``HMP_OSM_FILE``: a local file every URL-named extract resolves to (offline use); unset.
- ``HMP_OSM_DIR``: a folder of local extracts, where a URL-named extract is found by its sha256; unset.
- ``HMP_BACKEND`` / ``HMP_SCHEDULER``: parallel backend (``loky`` or ``dask``) and a Dask scheduler address.
"""

from __future__ import annotations

import os
from pathlib import Path

CACHE_DIR = "HMP_CACHE_DIR"
DATA_DIR = "HMP_DATA_DIR"
CARTO_DIR = "HMP_CARTO_DIR"
OSM_FILE = "HMP_OSM_FILE"
OSM_DIR = "HMP_OSM_DIR"
BACKEND = "HMP_BACKEND"
SCHEDULER = "HMP_SCHEDULER"


def _get(name: str) -> str | None:
    """The variable's value; an empty one counts as unset."""
    return os.environ.get(name) or None


def cache_dir() -> Path:
    """Root of the on-disk caches; each user of it keeps a subfolder (``lut``, ``osm``, ``tileserver``)."""
    value = _get(CACHE_DIR)
    return Path(value).expanduser() if value else Path.home() / ".cache" / "hmp-drl"


def data_dir() -> Path:
    """Where a city's stage outputs go (``<data_dir>/<city>/``)."""
    return Path(_get(DATA_DIR) or "data")


def carto_dir() -> Path:
    """State of the carto stack: its style, configuration, tile cache and the pids it started."""
    return Path(_get(CARTO_DIR) or "/var/lib/hmp-drl-carto")


def osm_file_override() -> Path | None:
    """The local extract that replaces every URL-named one (still checked against its sha256), if set."""
    value = _get(OSM_FILE)
    return Path(value).expanduser() if value else None


def osm_dir() -> Path | None:
    """The folder of local extracts that a URL-named extract is looked up in by its sha256, if set."""
    value = _get(OSM_DIR)
    return Path(value).expanduser() if value else None


def backend_name() -> str:
    """The default parallel backend."""
    return _get(BACKEND) or "loky"


def scheduler() -> str | None:
    """The default Dask scheduler address; None starts a local cluster."""
    return _get(SCHEDULER)


def child_environment(**extra: str) -> dict[str, str]:
    """This process's environment plus ``extra``, for a child process that must inherit it (apt-get)."""
    return {**os.environ, **extra}
