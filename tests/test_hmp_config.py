"""hmp run configs load with the paper's defaults, and bad ones are refused with the key named."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from hmp.errors import ConfigError
from hmp.learning.config import HmpConfig, load_config


def test_the_paper_config_is_the_defaults() -> None:
    """All but one: the paper stores its TD targets (Algorithm 2), which the default recomputes (the
    setting came after networks trained with recomputed ones, whose records keep their meaning)."""
    paper = load_config("paper")
    assert paper.train.rl_targets == "stored"
    assert (
        dataclasses.replace(paper, train=dataclasses.replace(paper.train, rl_targets="recomputed"))
        == HmpConfig()
    )
    smoke = load_config("smoke")
    assert (smoke.crowd.adults_per_spawn, smoke.crowd.bicycles_per_spawn, smoke.crowd.children_per_spawn) == (
        1,
        1,
        1,
    )


@pytest.mark.parametrize(
    ("text", "key", "message"),
    [
        ("[robott]\n", "robott", "unknown key"),
        ("[robot]\nspeed = 2.0\n", "robot.speed", "unknown key"),
        ("[robot]\nv_pref_m_s = 'fast'\n", "robot.v_pref_m_s", "expected float"),
        ("[robot]\nv_pref_m_s = -1.0\n", "robot.v_pref_m_s", "must be positive"),
        ("[crowd]\nadult_speed_m_s = [1.5, 0.5]\n", "crowd.adult_speed_m_s", "must be a range"),
        ("[train]\ngamma = 1.5\n", "train.gamma", "must be in (0, 1]"),
        ("[checkpoints]\nk = 2.5\n", "checkpoints.k", "expected int"),
        ("[train]\nrank_candidates = 1\n", "train.rank_candidates", "must be in 2..81"),
        ("[train]\nrank_temperature = 0.0\n", "train.rank_temperature", "must be positive"),
        ("[train]\ndagger_rounds = 2\n", "train.dagger_rounds", "set rank_weight > 0"),
        ("[train]\nrl_rank_weight = 1.0\n", "train.rl_rank_weight", "rank_weight > 0"),
        ("[train]\nrl_dagger_interval = 50\n", "train.rl_dagger_interval", "set rl_rank_weight > 0"),
        ("[train]\nrl_dagger_episodes = 0\n", "train.rl_dagger_episodes", "must be at least 1"),
    ],
)
def test_bad_configs_name_the_key(tmp_path: Path, text: str, key: str, message: str) -> None:
    path = tmp_path / "run.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.key == key and message in str(info.value)


def test_unknown_config_lists_the_known_ones() -> None:
    with pytest.raises(ConfigError, match=r"configs: .*paper"):
        load_config("nosuch")


def test_a_config_on_a_base_replaces_only_its_own_keys(tmp_path: Path) -> None:
    protocol = "[train]\nrl_episodes = 10\nil_epochs = 3\n[reward]\nsuccess = 2.0\n"
    (tmp_path / "protocol.toml").write_text(protocol)
    (tmp_path / "ablation.toml").write_text('base = "protocol.toml"\n[reward]\ncheckpoint = 0.0\n')
    (tmp_path / "deeper.toml").write_text('base = "ablation.toml"\n[train]\nil_epochs = 5\n')
    config = load_config(tmp_path / "deeper.toml")
    assert (config.train.rl_episodes, config.train.il_epochs) == (10, 5)
    assert (config.reward.success, config.reward.checkpoint) == (2.0, 0.0)
    assert config.robot == HmpConfig().robot
    assert (
        load_config("experiments/small-no-checkpoint-reward").train == load_config("experiments/small").train
    )


@pytest.mark.parametrize(
    ("files", "message"),
    [
        ({"a.toml": 'base = "b.toml"\n', "b.toml": 'base = "a.toml"\n'}, "cycle"),
        ({"a.toml": "base = 3\n"}, "must be a name or a .toml path"),
        ({"a.toml": 'base = "missing.toml"\n'}, "no config here"),
    ],
)
def test_bad_bases_are_refused(tmp_path: Path, files: dict[str, str], message: str) -> None:
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(tmp_path / "a.toml")
