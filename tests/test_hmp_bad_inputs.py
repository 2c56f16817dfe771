"""Every bad value given to hmp, on the command line or in a config, ends in one line naming it (rc 2)
before any work: no output folder is made. The rows are docs/bad-inputs.md's hmp table; on the small real
Kluuvi dataset."""

from __future__ import annotations

from pathlib import Path

import pytest

from hmp.__main__ import main
from hmp.learning.saved import shipped_names
from pipeline.frozen.dataset import Dataset

SHIPPED_LIST = ", ".join(shipped_names())
"""The networks under reports/models/, as a refusal names them: the list grows with each shipped one."""

CLI = [
    ("evaluate", ["--episodes", "-1"], "--episodes -1: must be at least 1"),
    ("evaluate", ["--episodes", "0"], "--episodes 0: must be at least 1"),
    ("evaluate", ["--seed", "-1"], "--seed -1: must be at least 0"),
    ("evaluate", ["--crowds", "0"], "--crowds 0: must be at least 1"),
    ("evaluate", ["--jobs", "-2"], "--jobs -2: must be at least 0"),
    ("evaluate", ["--envs-per-worker", "0"], "--envs-per-worker 0: must be at least 1"),
    ("evaluate", ["--policies", "x=missing.pt"], "missing.pt: no such file (a model written by hmp train"),
    (
        "evaluate",
        ["--policies", "dqn"],
        f"unknown policy 'dqn': give a baseline (path, orca, orca-goal), a shipped network ({SHIPPED_LIST})",
    ),
    ("evaluate", ["--policies", "orca", "orca"], "policy names must differ, got orca, orca"),
    ("evaluate", ["--compare", "sarl"], "--compare sarl: not one of the policies (orca, path)"),
    ("evaluate", ["--split", "val"], "--split val needs --splits"),
    ("diagnose", ["--episodes", "0"], "--episodes 0: must be at least 1"),
    ("train", ["--jobs", "-1"], "--jobs -1: must be at least 0"),
]
"""(command, arguments, the refusal's words): the command's other arguments are good."""

CONFIG = [
    ("train", "rl_episodes = -1", "[train.rl_episodes] must not be negative, got -1"),
    ("train", "il_episodes = -1", "[train.il_episodes] must not be negative, got -1"),
    ("train", "il_episodes = 0\nrl_episodes = 0", "[train.rl_episodes] 0 with il_episodes = 0"),
    ("train", "batch_size = 0", "[train.batch_size] must be at least 1, got 0"),
    ("train", "episodes_per_round = 0", "[train.episodes_per_round] must be at least 1, got 0"),
    ("train", "gamma = 1.5", "[train.gamma] must be in (0, 1], got 1.5"),
    ("train", "epsilon_start = 2.0", "[train.epsilon_end] need 0 <= epsilon_end <= epsilon_start <= 1"),
    ("train", "rank_candidates = 1", "[train.rank_candidates] must be in 2..81, got 1"),
    ("train", "rank_temperature = 0.0", "[train.rank_temperature] must be positive, got 0.0"),
    ("train", "rl_rank_states = -1", "[train.rl_rank_states] must not be negative, got -1"),
    ("train", "variant = 'dqn'", "[train.variant] must be one of sarl, eb-cadrl, hmp-drl, got 'dqn'"),
    ("train", "device = 'tpu'", "[train.device] must be one of cpu, cuda, auto, got 'tpu'"),
    (
        "train",
        "collect_runtime = 'tensorrt'",
        "[train.collect_runtime] must be one of torch, onnxruntime, got 'tensorrt'",
    ),
    ("train", "exploration = 'greedy'", "[train.exploration] must be one of uniform, safe, got 'greedy'"),
    ("reward", "collision_adult = 1.0", "[reward.collision_adult] 1.0 must not be positive"),
    ("reward", "collision_obstacle = 0.5", "[reward.collision_obstacle] 0.5 must not be positive"),
    ("reward", "success = 0.0", "[reward.success] 0.0 must be positive"),
    ("reward", "checkpoint = -0.3", "[reward.checkpoint] -0.3 must not be negative"),
    (
        "reward",
        "discomfort_factor_child = -1.0",
        "[reward.discomfort_factor_child] -1.0 must not be negative",
    ),
    ("reward", "time_max_s = 0.0", "[reward.time_max_s] 0.0 must be positive"),
    ("crowd", "dt_s = 0.0", "[crowd.dt_s] 0.0: must be positive"),
    ("crowd", "adults_per_spawn = -1", "[crowd.adults_per_spawn] -1: must be at least 1"),
    ("robot", "v_pref_m_s = 0.0", "[robot.v_pref_m_s] 0.0 must be positive"),
    ("checkpoints", "k = 0", "[checkpoints.k] 0 must be at least 1"),
    ("checkpoints", "aim = 'sideways'", "[checkpoints.aim] 'sideways' is not one of"),
    ("train", "no_such_setting = 1", "no_such_setting"),
]
"""(table, TOML lines in it over the smoke config, the refusal's words)."""


@pytest.fixture(scope="module")
def common(kluuvi_dataset: Dataset) -> dict[str, list[str]]:
    data = ["--data", *map(str, kluuvi_dataset.shard_dirs)]
    splits = ["--splits", str(kluuvi_dataset.splits_path)]
    return {"evaluate": data, "diagnose": [*data, *splits, "--checkpoint", "none.pt"],
            "train": [*data, *splits, "--config", "smoke"]}  # fmt: skip


def refused_in_one_line(capsys: pytest.CaptureFixture[str], words: str) -> None:
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 1 and err.startswith("error: ")
    assert words in err, err


@pytest.mark.parametrize(("command", "arguments", "words"), CLI, ids=[" ".join(a) for _, a, _ in CLI])
def test_a_bad_command_line_value_is_one_line_before_any_work(
    common: dict[str, list[str]], tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str,
    arguments: list[str], words: str,
) -> None:  # fmt: skip
    out = tmp_path / "out"
    assert main([command, *common[command], *arguments, "--out", str(out)]) == 2
    refused_in_one_line(capsys, words)
    assert not out.exists()


@pytest.mark.parametrize(("table", "lines", "words"), CONFIG, ids=[line for _, line, _ in CONFIG])
def test_a_bad_config_value_is_one_line_naming_its_key_before_any_work(
    common: dict[str, list[str]], tmp_path: Path, capsys: pytest.CaptureFixture[str], table: str, lines: str,
    words: str,
) -> None:  # fmt: skip
    config, out = tmp_path / "bad.toml", tmp_path / "run"
    config.write_text(f'base = "smoke"\n\n[{table}]\n{lines}\n')
    args = ["train", *common["train"][:-2], "--config", str(config), "--out", str(out)]
    assert main(args) == 2
    refused_in_one_line(capsys, words)
    assert not out.exists()
