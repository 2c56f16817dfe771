"""The baselines on a small real Helsinki dataset: pure pursuit reaches the goal with no crowd; with the
paper's crowd both policies run to an end event, deterministically."""

from __future__ import annotations

import numpy as np
import pytest

from hmp.sim.config import SimConfig
from hmp.sim.controllers import OrcaRobot, PathFollower, make_policy, one_step_gaps
from hmp.sim.crowd import CrowdConfig
from hmp.sim.env import CrowdNavEnv
from hmp.sim.robot import RobotState
from hmp.sim.rollout import run_episode
from pipeline.frozen.dataset import Dataset

NO_CROWD = SimConfig(crowd=CrowdConfig(adults_per_spawn=0, bicycles_per_spawn=0, children_per_spawn=0))
"""The robot alone with the buildings."""


@pytest.fixture(scope="module")
def dataset(kluuvi_dataset: Dataset) -> Dataset:
    return kluuvi_dataset


@pytest.mark.parametrize("policy", [PathFollower, OrcaRobot])
def test_pursuit_reaches_the_goal_without_a_crowd(dataset: Dataset, policy: type) -> None:
    env = CrowdNavEnv(dataset, NO_CROWD)
    for episode_id in dataset.episode_ids():
        result = run_episode(env, policy(), episode_id)
        assert result.outcome == "success", result
        assert env.last_checkpoint == len(env.checkpoints) - 1  # every checkpoint on the way was reached


@pytest.mark.parametrize("name", ["path", "orca"])
def test_with_the_papers_crowd_both_run_to_an_end_event_the_same_way_twice(
    dataset: Dataset, name: str
) -> None:
    env = CrowdNavEnv(dataset, SimConfig())
    episode_id = dataset.episode_ids()[0]
    first = run_episode(env, make_policy(name), episode_id, seed=3)
    assert first.outcome in ("success", "collision", "timeout")
    assert (first.hit is not None) == (first.outcome == "collision")
    assert run_episode(env, make_policy(name), episode_id, seed=3) == first


def test_orca_keeps_a_positive_one_step_gap_when_one_exists(dataset: Dataset) -> None:
    env = CrowdNavEnv(dataset, SimConfig())
    env.reset(seed=1, options={"episode": dataset.episode_ids()[0]})
    policy = OrcaRobot()
    for _ in range(60):
        gaps = one_step_gaps(env)
        action = policy.act(env)
        assert gaps[action] > 0 or gaps.max() <= 0
        if any(env.step(action)[2:4]):
            break


def test_orca_steps_away_from_a_wall_it_stands_within_its_clearance_of(dataset: Dataset) -> None:
    env = CrowdNavEnv(dataset, NO_CROWD)
    policy = OrcaRobot()
    env.reset(seed=0, options={"episode": dataset.episode_ids()[0]})
    policy.act(env)  # the pursuit starts on this episode's path
    around = np.arange(-15, 15, 0.02)
    xs, ys = np.meshgrid(env.robot.x_m + around, env.robot.y_m + around)
    points = np.stack([xs.ravel(), ys.ravel()], axis=1)
    gaps = env.field.clearance(points) - env.config.robot.radius_m
    near = points[(gaps > 0.01) & (gaps < 0.04)]
    near = near[np.argsort(np.linalg.norm(near - env.robot.position, axis=1))[:20]]
    assert len(near), "the map has no spot 1-4 cm from a wall"
    for x, y in near:
        env.robot = RobotState(float(x), float(y), env.robot.heading_rad)
        standing = one_step_gaps(env)[0]
        assert 0 < standing <= policy.clearance_m
        action = policy.act(env)
        assert action != 0 and one_step_gaps(env)[action] >= standing  # it moves, and no closer


def test_an_unknown_policy_is_refused() -> None:
    with pytest.raises(ValueError, match="path, orca"):
        make_policy("greedy")
