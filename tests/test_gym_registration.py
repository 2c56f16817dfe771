"""``gymnasium.make("hmp/CityCrowd-v0", ...)``: the registered id gives the simulator over real shards, with
the shipped protocol's task, episodes from the split asked for, and an outside agent loop that runs to the
episode's end the same way twice from one seed."""

from __future__ import annotations

import subprocess
import sys
from typing import Any

import gymnasium
import numpy as np
import pytest

import hmp
from hmp.learning.config import load_config
from hmp.sim.config import SimConfig
from hmp.sim.env import CrowdNavEnv
from pipeline.base.errors import DatasetError
from pipeline.frozen.dataset import Dataset


def make(dataset: Dataset, **kwargs: Any) -> gymnasium.Env:
    return gymnasium.make(hmp.ENV_ID, data=dataset.shard_dirs[0], splits=dataset.splits_path, **kwargs)


def toward_goal(env: CrowdNavEnv) -> int:
    """An outside agent: the action whose next position is nearest the goal, from the env's public
    look-ahead, as a user's algorithm might."""
    look = env.lookahead()
    return int(np.argmin(look.robot[:, 0]))  # feature 0 is the distance to the goal


def run_episode(env: gymnasium.Env, seed: int) -> tuple[str, list[float], str]:
    _, info = env.reset(seed=seed)
    rewards: list[float] = []
    while True:
        action = toward_goal(env.unwrapped)  # type: ignore[arg-type]
        _, reward, terminated, truncated, end = env.step(action)
        rewards.append(float(reward))
        if terminated or truncated:
            return info["episode"], rewards, end["outcome"]


def test_the_id_gives_the_simulator_with_the_protocols_task(kluuvi_dataset: Dataset) -> None:
    env = make(kluuvi_dataset, split="val")
    inner = env.unwrapped
    assert isinstance(inner, CrowdNavEnv)
    protocol = load_config("protocol")
    assert inner.config.simulation == protocol.simulation
    assert inner.config.simulation != SimConfig().simulation  # the protocol is not the paper's defaults
    assert env.observation_space == inner.observation_space and env.action_space.n == 81  # type: ignore[attr-defined]


def test_episodes_come_from_the_split_asked_for(kluuvi_dataset: Dataset) -> None:
    env = make(kluuvi_dataset, split="val")
    val = set(kluuvi_dataset.episode_ids("val"))
    drawn = {env.reset(seed=seed)[1]["episode"] for seed in range(12)}
    assert drawn <= val and len(drawn) > 1


def test_an_outside_agent_loop_runs_to_the_end_the_same_way_twice(kluuvi_dataset: Dataset) -> None:
    env = make(kluuvi_dataset, split="train", config=SimConfig())
    first, second = run_episode(env, seed=5), run_episode(env, seed=5)
    assert first == second
    _, rewards, outcome = first
    assert outcome in {"success", "collision", "timeout"} and len(rewards) > 1


def test_the_module_form_registers_on_make_in_a_fresh_process(kluuvi_dataset: Dataset) -> None:
    code = (
        "import gymnasium, sys; "
        f"env = gymnasium.make('hmp:{hmp.ENV_ID}', data=sys.argv[1], split=None); "
        "print(env.reset(seed=0)[1]['episode'])"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(kluuvi_dataset.shard_dirs[0])], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() in kluuvi_dataset.episode_ids()


def test_a_folder_without_shards_is_refused_with_what_makes_them(tmp_path) -> None:
    with pytest.raises(DatasetError, match="make"):
        gymnasium.make(hmp.ENV_ID, data=tmp_path / "shards")
