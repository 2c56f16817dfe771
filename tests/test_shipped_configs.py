"""Every config and overlay shipped under configs/ loads: a key mistyped or a value out of range in one of
them is refused by name when it is read, so a file that no test trains with cannot rot unseen."""

from dataclasses import replace
from pathlib import Path

import pytest

from hmp.learning.config import load_config

CONFIGS = sorted((Path(__file__).parents[1] / "configs").rglob("*.toml"))


def test_there_are_configs_to_check() -> None:
    assert len(CONFIGS) > 20 and any(p.name == "protocol.toml" for p in CONFIGS)


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: str(p.relative_to(p.parents[1])))
def test_a_shipped_config_loads(path: Path) -> None:
    load_config(path)


def test_the_city_balanced_experiment_is_the_protocol_but_for_its_draw() -> None:
    balanced, protocol = load_config("experiments/city-balanced"), load_config("protocol")
    assert balanced.train.city_weighting == 1.0 and protocol.train.city_weighting == 0.0
    assert replace(balanced, train=replace(balanced.train, city_weighting=0.0)) == protocol
