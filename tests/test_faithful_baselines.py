"""The paper's baselines as their own papers define them (``configs/baselines/``): their look-ahead never
sees the global path's checkpoints, in their state or their reward, while HMP-DRL's does; their teacher
drives for the goal; and ``make reproduce`` trains each with its own config."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from hmp.learning.config import load_config
from hmp.learning.inference import network_value
from hmp.learning.model import ValueNetwork, preset
from hmp.learning.policy import ValuePolicy
from hmp.learning.saved import load_model, save_model
from hmp.reproduce import FAITHFUL, PATH_INFORMED, networks
from hmp.sim.controllers import GoalTarget, Pursuit, teacher
from hmp.sim.env import CrowdNavEnv
from pipeline.frozen.dataset import Dataset

PROTOCOL = "protocol"
ABLATION = "ablations/no-checkpoint-reward"


@pytest.fixture(scope="module")
def dataset(kluuvi_dataset: Dataset) -> Dataset:
    return kluuvi_dataset


def scores_before_and_after_moving_the_checkpoints(
    dataset: Dataset, tmp_path: Path, name: str
) -> tuple[np.ndarray, np.ndarray]:
    """The 81 look-ahead scores of a network saved with ``name``'s config, at an episode's start, before and
    after its checkpoints move (the first onto a point one step ahead, so that some candidates enter it)."""
    config = load_config(PROTOCOL, FAITHFUL.get(name))
    if name in PATH_INFORMED:
        config = dataclasses.replace(
            config, train=dataclasses.replace(config.train, variant=PATH_INFORMED[name])
        )
    torch.manual_seed(0)
    net = ValueNetwork(preset(config.train.variant)).eval()
    save_model(tmp_path / f"{name}.pt", net, config)
    model = load_model(tmp_path / f"{name}.pt")  # as evaluation loads it: scored with its own reward
    env = CrowdNavEnv(dataset, model.observing(config), split="train")
    env.reset(seed=3, options={"episode": dataset.episode_ids("train")[0]})
    policy = ValuePolicy(network_value(model.net), model.discount)
    before = policy.scores(env)
    ahead = env.robot.position + 0.75 * (env.goal - env.robot.position) / np.linalg.norm(
        env.goal - env.robot.position
    )
    moved = np.vstack([ahead, env.checkpoints.centres[1:] + 7.0])  # every candidate ends inside the first
    env.checkpoints = dataclasses.replace(env.checkpoints, centres=moved)
    env.visited = np.zeros(len(moved), dtype=bool)
    return before, policy.scores(env)


@pytest.mark.parametrize("name", sorted(FAITHFUL))
def test_a_faithful_baseline_s_look_ahead_does_not_change_when_the_checkpoints_move(
    dataset: Dataset, tmp_path: Path, name: str
) -> None:
    before, after = scores_before_and_after_moving_the_checkpoints(dataset, tmp_path, name)
    np.testing.assert_array_equal(before, after)


@pytest.mark.parametrize("name", ["hmp-drl", "sarl-path"])
def test_a_network_trained_with_r_cp_reads_the_moved_checkpoints(
    dataset: Dataset, tmp_path: Path, name: str
) -> None:
    """The counterpart that shows the test above can fail: the same move changes the scores of HMP-DRL (its
    state and R_cp) and of the path-informed SARL (whose state holds no checkpoint: R_cp alone)."""
    before, after = scores_before_and_after_moving_the_checkpoints(dataset, tmp_path, name)
    assert np.abs(after - before).max() > 0.1


def test_the_faithful_teacher_drives_for_the_goal_and_hmp_drl_s_along_the_path() -> None:
    assert isinstance(teacher("goal").pursuit, GoalTarget) and isinstance(teacher("path").pursuit, Pursuit)
    for name in FAITHFUL:
        assert load_config(PROTOCOL, FAITHFUL[name]).train.teacher == "goal"
    assert load_config(PROTOCOL).train.teacher == "path"


def test_reproduce_trains_each_baseline_with_its_own_config_and_the_path_informed_pair_with_the_protocol(
    tmp_path: Path,
) -> None:
    nets = {n.name: n for n in networks(PROTOCOL, ABLATION, tmp_path)}
    protocol = load_config(PROTOCOL)
    assert set(nets) == {*FAITHFUL, *PATH_INFORMED, "hmp-drl", "hmp-drl-no-r-cp"}
    for name, variant in PATH_INFORMED.items():
        informed = nets[name].config
        assert informed.train.variant == variant and informed.reward == protocol.reward
        assert informed.train.teacher == "path"
    for name in FAITHFUL:
        own = nets[name].config
        assert own.train.variant == name and own.reward.checkpoint == 0 and own.train.teacher == "goal"
        # the protocol's training as it is: only the variant, the teacher and the reward differ
        assert dataclasses.replace(own.train, variant="hmp-drl", teacher="path") == protocol.train
        assert own.crowd == protocol.crowd and own.robot == protocol.robot
    assert len({n.run for n in nets.values()}) == len(nets)  # every network its own run folder


def test_the_paper_s_protocol_has_its_ablation_and_every_network(tmp_path: Path) -> None:
    """`make reproduce PROTOCOL=configs/paper.toml` finds its ablation and builds all six networks (it
    failed on the missing file before), with the paper's 100 SGD steps per episode."""
    nets = {n.name: n for n in networks("paper", "ablations/no-checkpoint-reward", tmp_path)}
    assert len(nets) == 6 and nets["hmp-drl-no-r-cp"].config.reward.checkpoint == 0
    train = nets["hmp-drl"].config.train
    assert train.train_batches == 100 * train.episodes_per_round
