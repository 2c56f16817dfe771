"""The simulator as a user's agent loop meets it: ``gymnasium.make("hmp/CityCrowd-v0", data=..., split=...)``.

It lives on the learning floor because the crowd, robot, checkpoints and reward it sets up come from a run
config (:func:`hmp.learning.config.load_config`): by default the shipped protocol, so that an outside
algorithm trains and is scored on the task the shipped planner was (``configs/protocol.toml``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from hmp.learning.config import load_config
from hmp.sim.config import SimConfig
from hmp.sim.env import CrowdNavEnv, ObservationConfig
from pipeline.frozen.dataset import Dataset


def make_city_crowd(
    data: str | Path | Sequence[str | Path],
    split: str | None = None,
    splits: str | Path | None = None,
    config: str | Path | SimConfig = "protocol",
    observation: ObservationConfig = ObservationConfig(),  # noqa: B008 - frozen, so one shared default is safe
) -> CrowdNavEnv:
    """A :class:`~hmp.sim.env.CrowdNavEnv` over one or more shard folders.

    ``data``: ``data/<city>/shards`` (or several). ``split``: draw episodes from ``train``, ``val`` or
    ``test`` of the ``splits`` table (``data/<city>/splits/splits.parquet``); no ``split``: every episode.
    ``config``: a config name under ``configs/``, a ``.toml`` path, or a :class:`~hmp.sim.config.SimConfig`.
    """
    folders = [data] if isinstance(data, (str, Path)) else list(data)
    dataset = Dataset(folders, splits=splits)
    sim = config if isinstance(config, SimConfig) else load_config(config)
    return CrowdNavEnv(dataset, sim, split=split, observation=observation)
