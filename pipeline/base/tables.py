"""Settings files (city recipes, hmp run configs): TOML tables checked against frozen dataclasses.

Every field's annotation is its type (str, int, float, bool, ``X | None``, ``tuple[X, ...]``) and every
default its default; an unknown key, a wrong type or a missing required field raises an error naming the
key, the value found and what is allowed. A dataclass checks its own values in ``__post_init__`` and
raises :class:`InvalidSetting`; the error names the key within the table. Errors are made by the caller's
``error(where, key, message)``, so each package raises its own.
"""

from __future__ import annotations

import math
import types
import typing
from collections.abc import Callable
from dataclasses import MISSING, fields
from typing import Any, TypeVar, get_type_hints

from pipeline.base.errors import SettingsError

T = TypeVar("T")
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
"""TOML's integers are 64-bit; :mod:`tomllib` reads longer ones as they are, and they overflow later (numpy,
Arrow), so they are refused here."""
ErrorFactory = Callable[[str, str, str], Exception]
"""Makes the error to raise from ``(where, key, message)``: an exception class such as
:class:`~pipeline.base.errors.RecipeError` will do."""


class InvalidSetting(ValueError):
    """A settings dataclass refuses one of its values; ``key`` is relative to its table (``zoom``,
    ``occupied[0]``), and :func:`settings_table` prefixes the table's name."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}")


def reject_unknown(
    raw: dict[str, Any], allowed: set[str], where: str, prefix: str, error: ErrorFactory = SettingsError
) -> None:
    """Refuse keys that are not settings."""
    for key in raw:
        if key not in allowed:
            raise error(where, prefix + key, f"unknown key; allowed: {', '.join(sorted(allowed))}")


def typed_value(value: Any, expected: Any, where: str, key: str, error: ErrorFactory = SettingsError) -> Any:
    """Check ``value`` against a simple annotation (str, int, float, bool, X | None): a bool is no int, a
    float must be finite (TOML has ``nan`` and ``inf``), an int must fit in 64 bits."""
    if typing.get_origin(expected) is tuple:  # tuple[str, ...], written as a TOML array
        if not isinstance(value, list):
            raise error(where, key, f"{value!r} has type {type(value).__name__}; expected an array")
        item_type = typing.get_args(expected)[0]
        return tuple(typed_value(v, item_type, where, f"{key}[{i}]", error) for i, v in enumerate(value))
    options = typing.get_args(expected) if isinstance(expected, types.UnionType) else (expected,)
    for option in options:
        if option is type(None) and value is None:
            return value
        is_number = isinstance(value, int | float) and not isinstance(value, bool)  # True is no count
        if (option is float and is_number) or (option is int and type(value) is int):
            if isinstance(value, int) and not INT64_MIN <= value <= INT64_MAX:
                raise error(where, key, f"{value} is outside the 64-bit integers TOML allows")
            if not math.isfinite(value):
                raise error(where, key, f"{value!r} is not a finite number")
            return float(value) if option is float else value
        if option in (str, bool) and type(value) is option:
            return value
    names = " or ".join("none" if o is type(None) else o.__name__ for o in options)
    raise error(where, key, f"{value!r} has type {type(value).__name__}; expected {names}")


def settings_table(
    cls: type[T], raw: Any, where: str, section: str, error: ErrorFactory = SettingsError
) -> T:
    """Build a settings dataclass from a TOML table, checking keys and types, then its own checks: an
    :class:`InvalidSetting` names ``section.key``, any other ``ValueError`` the section."""
    if not isinstance(raw, dict):
        raise error(where, section, f"must be a table, got {type(raw).__name__}")
    hints = get_type_hints(cls)
    names = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    reject_unknown(raw, names, where, f"{section}.", error)
    values = {}
    for f in fields(cls):  # type: ignore[arg-type]
        if f.name in raw:
            values[f.name] = typed_value(raw[f.name], hints[f.name], where, f"{section}.{f.name}", error)
        elif f.default is MISSING:
            raise error(where, f"{section}.{f.name}", "is missing")
    try:
        return cls(**values)
    except InvalidSetting as exc:
        raise error(where, f"{section}.{exc.key}", exc.message) from exc
    except ValueError as exc:
        raise error(where, section, str(exc)) from exc
