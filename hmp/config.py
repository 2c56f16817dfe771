"""hmp run configs: one TOML file (``configs/<name>.toml``) with a table per part of the system.

``[crowd]``, ``[robot]``, ``[checkpoints]``, ``[reward]`` and ``[train]`` hold the fields of
:class:`~hmp.sim.crowd.CrowdConfig`, :class:`~hmp.sim.robot.RobotConfig`,
:class:`~hmp.sim.checkpoints.CheckpointConfig`, :class:`~hmp.sim.reward.RewardConfig` and
:class:`~hmp.learning.config.TrainConfig`; every field defaults to the paper's value (or, where the paper
states none, to a documented choice), so an empty file is the paper's set-up. Unknown keys, wrong types
and bad values are refused with the key named.

A config may start from another: a top-level ``base = "small"`` (a config name, or a ``.toml`` path relative
to the file) loads that one first, and the file's own keys replace the base's key by key. An ablation is
then its one changed line, not a copy of the protocol.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from hmp.errors import ConfigError
from hmp.learning.config import TrainConfig
from hmp.sim.checkpoints import CheckpointConfig
from hmp.sim.crowd import CrowdConfig
from hmp.sim.reward import RewardConfig
from hmp.sim.robot import RobotConfig
from pipeline.jobs.tables import reject_unknown, settings_table

CONFIGS_DIR = Path(__file__).resolve().parent.parent / "configs"
SECTIONS = {
    "crowd": CrowdConfig,
    "robot": RobotConfig,
    "checkpoints": CheckpointConfig,
    "reward": RewardConfig,
    "train": TrainConfig,
}


@dataclass(frozen=True)
class HmpConfig:
    """Everything a simulation run is set up with."""

    crowd: CrowdConfig = field(default_factory=CrowdConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    checkpoints: CheckpointConfig = field(default_factory=CheckpointConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def as_json(self) -> dict[str, Any]:
        """The config as plain JSON values: what run and evaluation folders record."""
        return json.loads(json.dumps(asdict(self)))

    @property
    def simulation(self) -> dict[str, Any]:
        """The config without its training part, as JSON values: what an evaluation's results depend on."""
        return {k: v for k, v in self.as_json().items() if k != "train"}


def with_defaults(held: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    """A recorded config with the settings added since it was written at their defaults: a run written
    before a setting existed ran as its default says."""
    out = dict(defaults)
    for key, value in held.items():
        both = isinstance(value, dict) and isinstance(defaults.get(key), dict)
        out[key] = with_defaults(value, defaults[key]) if both else value
    return out


AGENTS_PER_SPAWN = {12: 4, 3: 1}
"""The paper's two scenarios by agents per spawn: 4 + 4 + 4 and 1 + 1 + 1 of each type."""


def with_agents_per_spawn(config: HmpConfig, agents: int) -> HmpConfig:
    """The config with one of the paper's crowd scenarios (12 or 3 agents per spawn)."""
    if agents not in AGENTS_PER_SPAWN:
        raise ConfigError("--agents", "agents", f"the paper's scenarios are {sorted(AGENTS_PER_SPAWN)}")
    each = AGENTS_PER_SPAWN[agents]
    crowd = replace(config.crowd, adults_per_spawn=each, bicycles_per_spawn=each, children_per_spawn=each)
    return replace(config, crowd=crowd)


def config_path(name: str) -> Path:
    """``paper`` -> ``configs/paper.toml``; a path to a ``.toml`` file is returned as is."""
    candidate = Path(name)
    return candidate if candidate.suffix == ".toml" else CONFIGS_DIR / f"{name}.toml"


def load_config(name: str | Path) -> HmpConfig:
    """Load and check a run config by name or path."""
    path = config_path(str(name))
    where = str(path)
    raw = _read_tables(path, ())
    reject_unknown(raw, set(SECTIONS), where, "", ConfigError)
    parts = {}
    for section, cls in SECTIONS.items():
        try:
            parts[section] = settings_table(cls, raw.get(section, {}), where, section, ConfigError)
        except ValueError as exc:  # a value the part itself refuses (a range, a count)
            raise ConfigError(where, section, str(exc)) from exc
    return HmpConfig(**parts)


def _read_tables(path: Path, chain: tuple[Path, ...]) -> dict[str, Any]:
    """A config file's tables, merged over those of its ``base`` (recursively), key by key."""
    where = str(path)
    if not path.is_file():
        names = ", ".join(sorted(p.stem for p in CONFIGS_DIR.glob("*.toml")))
        raise ConfigError(where, "file", f"no config here; configs: {names}")
    if path.resolve() in chain:
        raise ConfigError(where, "base", "configs name each other as base in a cycle")
    try:
        raw: dict[str, Any] = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(where, "toml", f"not valid TOML: {exc}") from exc
    base = raw.pop("base", None)
    if base is None:
        return raw
    if not isinstance(base, str):
        raise ConfigError(where, "base", f"must be a config name or a .toml path, got {base!r}")
    base_path = path.parent / base if base.endswith(".toml") else config_path(base)
    merged = _read_tables(base_path, (*chain, path.resolve()))
    for section, table in raw.items():
        below = merged.get(section)
        merged[section] = {**below, **table} if isinstance(below, dict) and isinstance(table, dict) else table
    return merged
