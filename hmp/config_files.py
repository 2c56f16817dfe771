"""Run-config files: TOML under ``configs/``, tables into dataclasses.

A config may start from another: a top-level ``base = "paper"`` (a config name, or a ``.toml`` path relative
to the file), read by the pipeline's one settings reader (:mod:`pipeline.base.toml_files`), so an ablation is
its one changed line. Which tables exist is the caller's dataclass (:func:`load_sections`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, TypeVar, get_type_hints

from hmp.errors import ConfigError
from pipeline.base.tables import reject_unknown, settings_table
from pipeline.base.toml_files import merged_tables, read_settings

CONFIGS_DIR = Path(__file__).resolve().parent.parent / "configs"
C = TypeVar("C")


def config_path(name: str) -> Path:
    """``paper`` -> ``configs/paper.toml``, ``experiments/small`` -> ``configs/experiments/small.toml``; a
    path to a ``.toml`` file is returned as is."""
    candidate = Path(name)
    return candidate if candidate.suffix == ".toml" else CONFIGS_DIR / f"{name}.toml"


def load_sections(name: str | Path, cls: type[C], overlay: str | Path | None = None) -> C:
    """The dataclass ``cls`` whose fields are dataclasses, one per TOML table, from a config name or path;
    an ``overlay`` config's keys (its own ``base`` chain and all) replace the config's, key by key."""
    path = config_path(str(name))
    where = str(path) if overlay is None else f"{path} + {config_path(str(overlay))}"
    raw = read_tables(path)
    if overlay is not None:
        raw = merged_tables(raw, read_tables(config_path(str(overlay))))
    return sections_of(raw, cls, where)


def sections_of(raw: dict[str, Any], cls: type[C], where: str) -> C:
    """The dataclass ``cls`` from tables (a config file's, or a config a run or evaluation recorded),
    checked key by key and type by type; ``where`` names their source in errors."""
    hints = get_type_hints(cls)
    sections = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    reject_unknown(raw, set(sections), where, "", ConfigError)
    parts = {s: settings_table(hints[s], raw.get(s, {}), where, s, ConfigError) for s in sections}
    return cls(**parts)


def read_tables(path: Path) -> dict[str, Any]:
    """A config file's tables, merged over those of its ``base`` chain, key by key."""
    return read_settings(
        path, config_path, ConfigError, f"no config here; configs: {', '.join(config_names())}"
    )


def config_names() -> list[str]:
    """The names ``--config`` takes: the files under ``configs/``, each without its suffix."""
    return sorted(p.relative_to(CONFIGS_DIR).with_suffix("").as_posix() for p in CONFIGS_DIR.rglob("*.toml"))


def with_defaults(held: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    """A recorded config with the settings added since it was written at their defaults: a run written
    before a setting existed ran as its default says."""
    out = dict(defaults)
    for key, value in held.items():
        both = isinstance(value, dict) and isinstance(defaults.get(key), dict)
        out[key] = with_defaults(value, defaults[key]) if both else value
    return out
