"""The teacher's stored choices and the ranking loss of imitation, with DAgger, on a real Helsinki dataset:
stored look-aheads rebuild the env's own candidates, labelling does not change the teacher's driving, the
loss teaches the network the teacher's actions, and a run killed in DAgger resumes as if never stopped."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from hmp.data import DataSpec
from hmp.learning.choices import ChoiceRecorder, Choices
from hmp.learning.config import HmpConfig, load_config
from hmp.learning.model import network_from
from hmp.learning.train import Ranking, Run, sgd_step, tensors, train
from hmp.sim.controllers import OrcaRobot
from hmp.sim.env import CrowdNavEnv
from hmp.sim.rollout import run_episode
from pipeline.frozen.dataset import Dataset

SMOKE = load_config("smoke")
RADIUS = SMOKE.robot.radius_m
DISCOUNT = SMOKE.discount(0.99).per_step


@pytest.fixture(scope="module")
def data(kluuvi_dataset: Dataset) -> DataSpec:
    return DataSpec(kluuvi_dataset.shard_dirs, kluuvi_dataset.splits_path)


@pytest.fixture(scope="module")
def taught(data: DataSpec) -> tuple[CrowdNavEnv, ChoiceRecorder]:
    """One ORCA episode with every state's choice stored."""
    env = CrowdNavEnv(data.open(), SMOKE)
    recorder = ChoiceRecorder(OrcaRobot())
    run_episode(env, recorder, data.open().episode_ids("train")[0], 3)
    return env, recorder


def test_stored_choices_rebuild_the_env_lookahead_candidates(taught) -> None:
    env, recorder = taught
    assert len(recorder.looks) > 20
    for step in (0, len(recorder.looks) // 2, len(recorder.looks) - 1):
        look = recorder.looks[step]
        one = Choices.of([look], [recorder.actions[step]], env.max_entities)
        batch = one.sample(np.random.default_rng(step), 1, 81, RADIUS)
        actions = batch.actions[0]
        assert actions[0] == recorder.actions[step] and sorted(actions) == list(range(81))
        n = len(look.scene.radii)
        assert batch.mask[:, :n].all() and not batch.mask[:, n:].any()
        np.testing.assert_allclose(batch.entities[:, :n], look.entities[actions], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(batch.robot, look.robot[actions], rtol=1e-6, atol=1e-5)
        np.testing.assert_array_equal(batch.done[0], look.done[actions])
        np.testing.assert_allclose(batch.reward[0], look.reward[actions], rtol=1e-6)


def test_a_sample_draws_distinct_other_candidates_after_the_teachers(taught) -> None:
    env, recorder = taught
    choices = Choices.of(recorder.looks, recorder.actions, env.max_entities)
    batch = choices.sample(np.random.default_rng(0), 32, 16, RADIUS)
    assert batch.robot.shape[0] == batch.entities.shape[0] == 32 * 16 and batch.reward.shape == (32, 16)
    for row in batch.actions:
        assert len(set(row.tolist())) == 16
    assert set(batch.actions[:, 0].tolist()) <= set(recorder.actions)


def test_labelling_leaves_the_teachers_episode_as_it_was(data: DataSpec, taught) -> None:
    env, recorder = taught
    episode = data.open().episode_ids("train")[0]
    alone = run_episode(env, OrcaRobot(), episode, 3)
    labelled = run_episode(env, ChoiceRecorder(OrcaRobot(), stride=3), episode, 3)
    assert alone == labelled
    assert len(recorder.actions) == alone.steps


def test_the_ranking_loss_teaches_the_teachers_actions(taught) -> None:
    env, recorder = taught
    steps = np.linspace(0, len(recorder.looks) - 1, 8).astype(int)
    singles = [Choices.of([recorder.looks[i]], [recorder.actions[i]], env.max_entities) for i in steps]
    choices = Choices.concatenate(singles)
    torch.manual_seed(0)
    net = network_from("hmp-drl", batch_norm=False)
    optimiser = torch.optim.Adam(net.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)

    def agreement() -> float:
        """How often the greedy look-ahead over all 81 candidates picks the teacher's action."""
        hits = 0
        for single in singles:
            batch = single.sample(rng, 1, 81, RADIUS)
            with torch.no_grad():
                values = net.eval()(*tensors(batch.robot, batch.entities, batch.mask)).numpy()
            scores = batch.reward[0] + DISCOUNT * np.where(batch.done[0], 0.0, values)
            hits += int(np.argmax(scores) == 0)  # the teacher's candidate comes first
        return hits / len(singles)

    before = agreement()
    empty = (torch.zeros(0, 14), torch.zeros(0, env.max_entities, 11), torch.zeros(0, env.max_entities))
    for _ in range(300):
        ranking = Ranking(choices.sample(rng, 8, 16, RADIUS), DISCOUNT, 0.01, 1.0)
        sgd_step(net, optimiser, *empty, torch.zeros(0), ranking)
    assert agreement() >= max(0.75, before + 0.25)


def test_clipping_bounds_the_step_the_ranking_loss_takes(taught) -> None:
    env, recorder = taught
    choices = Choices.of(recorder.looks, recorder.actions, env.max_entities)
    empty = (torch.zeros(0, 14), torch.zeros(0, env.max_entities, 11), torch.zeros(0, env.max_entities))
    moved = {}
    for clip in (0.0, 1e-3):
        torch.manual_seed(0)
        net = network_from("hmp-drl", batch_norm=False)
        before = torch.cat([p.detach().flatten().clone() for p in net.parameters()])
        optimiser = torch.optim.SGD(net.parameters(), lr=1.0)
        ranking = Ranking(choices.sample(np.random.default_rng(0), 8, 16, RADIUS), DISCOUNT, 0.01, 1.0)
        _, rank_loss = sgd_step(net, optimiser, *empty, torch.zeros(0), ranking, clip)
        assert rank_loss > 0
        after = torch.cat([p.detach().flatten() for p in net.parameters()])
        moved[clip] = float(torch.linalg.vector_norm(after - before))
    assert moved[1e-3] == pytest.approx(1e-3, rel=1e-3) and moved[0.0] > 100 * moved[1e-3]


def ranked(**settings: object) -> HmpConfig:
    """The smoke config with the ranking loss in imitation and V-learning, and ``settings``."""
    train = dataclasses.replace(
        SMOKE.train, rank_weight=1.0, rl_rank_weight=1.0, batch_norm=False, il_lr=0.001, **settings
    )
    return dataclasses.replace(SMOKE, train=train)


def assert_same_final_weights(whole: Path, killed: Path) -> None:
    weights = (torch.load(d / "final.pt", weights_only=True)["weights"] for d in (whole, killed))
    for (name, a), b in zip(next(weights).items(), next(weights).values(), strict=True):
        assert torch.isfinite(a).all() and torch.equal(a, b), name


def phases_logged(run: Path) -> list[str]:
    return [line.split(",")[0] for line in (run / "train.csv").read_text().splitlines()[1:]]


def test_a_run_killed_in_dagger_resumes_as_if_never_stopped_and_ranks_in_v_learning(
    data: DataSpec, tmp_path: Path, monkeypatch
) -> None:
    config = ranked(dagger_rounds=2, dagger_episodes=2, dagger_epochs=1, rl_episodes=4)
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    train(data, config, whole, progress=False)
    save = Run.save

    def save_then_die(run: Run) -> None:
        save(run)
        if run.dagger_done == 1:
            raise KeyboardInterrupt  # just after the first round's checkpoint

    monkeypatch.setattr(Run, "save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        train(data, config, killed, progress=False)
    monkeypatch.setattr(Run, "save", save)
    run = train(data, config, killed, progress=False)
    assert run.dagger_done == 2 and run.il_epochs_done == 4
    assert run.choices is not None and len(run.choices) > 0
    assert_same_final_weights(whole, killed)
    assert phases_logged(whole) == ["il-demos", "il", "il", "dagger", "il", "dagger", "il", "rl"]


def test_dagger_in_v_learning_labels_the_greedy_policy_and_resumes_as_if_never_stopped(
    data: DataSpec, tmp_path: Path, monkeypatch
) -> None:
    config = ranked(rl_dagger_interval=4, rl_dagger_episodes=2)
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    label = Run.label_greedy
    stored: list[tuple[str, int, int]] = []

    def counted(run: Run, stream: int, start: int, count: int, desc: str, phase: str) -> None:
        before = len(run.choices) if run.choices is not None else 0
        label(run, stream, start, count, desc, phase)
        stored.append((phase, run.episodes, len(run.choices) - before))

    monkeypatch.setattr(Run, "label_greedy", counted)
    train(data, config, whole, progress=False)
    assert [(phase, episodes) for phase, episodes, _ in stored] == [("rl-dagger", 4), ("rl-dagger", 8)]
    assert all(added > 0 for _, _, added in stored)  # the ORCA robot labelled the greedy episodes' states
    assert phases_logged(whole) == ["il-demos", "il", "il", "rl", "rl-dagger", "rl", "rl-dagger"]

    def die_in_the_second_round(run: Run, *args) -> None:
        if run.episodes == 8:
            raise KeyboardInterrupt  # after episode 4's checkpoint, which holds the first round's labels
        label(run, *args)

    monkeypatch.setattr(Run, "label_greedy", die_in_the_second_round)
    with pytest.raises(KeyboardInterrupt):
        train(data, config, killed, progress=False)
    monkeypatch.setattr(Run, "label_greedy", label)
    run = train(data, config, killed, progress=False)
    assert run.choices is not None
    assert_same_final_weights(whole, killed)
