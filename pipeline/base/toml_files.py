"""One reader for every settings file, city recipes and run configs alike: TOML with a ``base`` chain.

A file may start from another: a top-level ``base = "NAME"`` (a name its caller resolves, or a ``.toml``
path relative to the file) is read first, and the file's own keys replace the base's, table by table and
key by key, so a variant is its changed lines. What the tables mean is the caller's
(:func:`pipeline.base.tables.settings_table`); errors are the caller's ``error(where, key, message)``.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipeline.base.tables import ErrorFactory

BASE_KEY = "base"


def read_settings(
    path: Path,
    resolve: Callable[[str], Path],
    error: ErrorFactory,
    missing: str,
    own: frozenset[str] = frozenset(),
    chain: tuple[Path, ...] = (),
) -> dict[str, Any]:
    """``path``'s tables over those of its ``base`` chain; ``resolve`` turns a base's name into a path,
    ``missing`` is the message for a file that is not there (saying what there is instead), and the
    top-level keys in ``own`` are each file's own (a recipe's ``name``: a variant must not write into its
    base's folder)."""
    where = str(path)
    if not path.is_file():
        raise error(where, "file", missing)
    if path.resolve() in chain:
        raise error(where, BASE_KEY, "files name each other as base in a cycle")
    raw = _parsed(path, error)
    base = raw.pop(BASE_KEY, None)
    if base is None:
        return raw
    if not isinstance(base, str):
        raise error(where, BASE_KEY, f"must be a name or a .toml path, got {base!r}")
    base_path = path.parent / base if base.endswith(".toml") else resolve(base)
    below = read_settings(base_path, resolve, error, missing, own, (*chain, path.resolve()))
    return merged_tables({k: v for k, v in below.items() if k not in own}, raw)


def _parsed(path: Path, error: ErrorFactory) -> dict[str, Any]:
    """One file's TOML, each way it can fail said in one line."""
    where = str(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise error(
            where, "file", f"is not UTF-8 text (byte {exc.start} is {exc.object[exc.start]:#04x})"
        ) from exc
    except OSError as exc:
        raise error(where, "file", f"cannot be read: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise error(where, "toml", f"not valid TOML: {exc}") from exc


def merged_tables(below: dict[str, Any], above: dict[str, Any]) -> dict[str, Any]:
    """``above``'s keys over ``below``'s, table by table and key by key."""
    merged = dict(below)
    for section, table in above.items():
        under = merged.get(section)
        merged[section] = {**under, **table} if isinstance(under, dict) and isinstance(table, dict) else table
    return merged
