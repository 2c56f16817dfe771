"""Saved models carry how the network was shown its checkpoints and the reward it was trained with, so an
evaluation runs each network with its own view and judgement of the task, on the small real Kluuvi
dataset; and the time step and preferred speed its values discount over, under which alone it runs."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from hmp.data import DataSpec
from hmp.errors import DiscountError, EvaluationError
from hmp.evaluation.evaluate import evaluate, run_chunk
from hmp.learning.config import HmpConfig, load_config
from hmp.learning.model import network_from
from hmp.learning.saved import SHIPPED, TrainedPolicy, load_model, policy_source, save_model, shipped_names
from hmp.reproduce import Scenario
from hmp.sim.config import Discount
from hmp.sim.controllers import Baseline
from hmp.sim.env import CrowdNavEnv
from pipeline.frozen.dataset import Dataset

SMOKE = load_config("smoke")


def aiming(config: HmpConfig, aim: str) -> HmpConfig:
    return dataclasses.replace(config, checkpoints=dataclasses.replace(config.checkpoints, aim=aim))


def rewarded(config: HmpConfig, **terms: float) -> HmpConfig:
    return dataclasses.replace(config, reward=dataclasses.replace(config.reward, **terms))


def stepping(config: HmpConfig, dt_s: float, v_pref_m_s: float) -> HmpConfig:
    crowd, robot = config.crowd, config.robot
    return dataclasses.replace(
        config,
        crowd=dataclasses.replace(crowd, dt_s=dt_s),
        robot=dataclasses.replace(robot, v_pref_m_s=v_pref_m_s),
    )


def saved(tmp_path: Path, variant: str, config: HmpConfig, stem: str = "") -> TrainedPolicy:
    torch.manual_seed(0)
    path = tmp_path / f"{variant}-{config.checkpoints.aim}{stem}.pt"
    config = dataclasses.replace(config, train=dataclasses.replace(config.train, variant=variant))
    save_model(path, network_from(variant).eval(), config)
    return TrainedPolicy(variant, path)


def test_a_network_is_evaluated_with_the_checkpoint_view_it_was_trained_with(
    kluuvi_dataset: Dataset, tmp_path: Path
) -> None:
    data = DataSpec(kluuvi_dataset.shard_dirs, kluuvi_dataset.splits_path)
    visible, paper = saved(tmp_path, "hmp-drl", aiming(SMOKE, "visible")), saved(tmp_path, "hmp-drl", SMOKE)
    seen = visible.observing(SMOKE)
    assert seen.checkpoints.aim == "visible" and seen.crowd == SMOKE.crowd and seen.reward == SMOKE.reward
    assert paper.observing(aiming(SMOKE, "visible")).checkpoints.aim == "checkpoint"
    episodes = data.open().episode_ids()[:6]
    runs = run_chunk(data, SMOKE, visible, episodes, seed=1)
    assert run_chunk(data, aiming(SMOKE, "visible"), visible, episodes, seed=1) == runs
    # The same weights shown the paper's checkpoints drive otherwise: the view reached the features.
    assert run_chunk(data, SMOKE, paper, episodes, seed=1) != runs


def test_an_evaluation_s_records_stand_whatever_checkpoint_view_or_scoring_reward_its_config_names(
    kluuvi_dataset: Dataset, tmp_path: Path
) -> None:
    data = DataSpec(kluuvi_dataset.shard_dirs, kluuvi_dataset.splits_path)
    policies = [Baseline("path"), saved(tmp_path, "hmp-drl", aiming(SMOKE, "visible"))]
    kept = {"split": None, "episodes": 2, "progress": False}
    first = evaluate(data, policies, tmp_path / "eval", SMOKE, **kept)
    assert evaluate(data, policies, tmp_path / "eval", aiming(SMOKE, "visible"), **kept) == first
    shaped = rewarded(SMOKE, checkpoint=0.0, discomfort_obstacle_m=1.0, discomfort_factor_obstacle=5.0)
    assert evaluate(data, policies, tmp_path / "eval", shaped, **kept) == first
    other_task = dataclasses.replace(SMOKE, checkpoints=dataclasses.replace(SMOKE.checkpoints, radius_m=4.0))
    with pytest.raises(EvaluationError, match="other settings"):
        evaluate(data, policies, tmp_path / "eval", other_task, **kept)


def test_a_network_without_checkpoint_features_and_a_baseline_see_the_evaluation_s_config(
    tmp_path: Path,
) -> None:
    sarl = saved(tmp_path, "sarl", aiming(SMOKE, "visible"))
    assert sarl.observing(SMOKE) == SMOKE
    assert Baseline("orca").observing(aiming(SMOKE, "visible")) == aiming(SMOKE, "visible")


def test_a_model_saved_before_the_view_was_saved_has_the_paper_s(tmp_path: Path) -> None:
    path = saved(tmp_path, "hmp-drl", aiming(SMOKE, "visible")).checkpoint
    old = torch.load(path, weights_only=True)
    del old["checkpoint_view"]
    torch.save(old, path)
    assert load_model(path).observing(aiming(SMOKE, "visible")).checkpoints.aim == "checkpoint"


def test_a_network_scores_its_look_ahead_with_the_reward_it_was_trained_with(
    kluuvi_dataset: Dataset, tmp_path: Path
) -> None:
    data = DataSpec(kluuvi_dataset.shard_dirs, kluuvi_dataset.splits_path)
    terms = {"checkpoint": 0.0, "discomfort_obstacle_m": 1.0, "discomfort_factor_obstacle": 5.0}
    trained = saved(tmp_path, "hmp-drl", rewarded(SMOKE, **terms), "-shaped")
    longer = rewarded(SMOKE, time_max_s=SMOKE.reward.time_max_s + 10)
    seen = trained.observing(longer)
    assert seen.reward == rewarded(longer, **terms).reward and seen.crowd == SMOKE.crowd
    episodes = data.open().episode_ids()[:3]
    runs = run_chunk(data, SMOKE, trained, episodes, seed=1)
    assert run_chunk(data, rewarded(SMOKE, **terms), trained, episodes, seed=1) == runs
    # The same weights in a file from before the reward was saved score with the paper's (R_cp = 0.3, no
    # obstacle discomfort), and drive otherwise: the saved reward reached the look-ahead.
    old = torch.load(trained.checkpoint, weights_only=True)
    del old["scoring_reward"]
    torch.save(old, tmp_path / "old.pt")
    assert run_chunk(data, SMOKE, TrainedPolicy("old", tmp_path / "old.pt"), episodes, seed=1) != runs


def test_a_network_is_refused_another_time_step_or_preferred_speed_in_one_line_naming_both(
    tmp_path: Path,
) -> None:
    trained = saved(tmp_path, "hmp-drl", SMOKE)
    assert trained.observing(SMOKE).crowd == SMOKE.crowd
    for dt_s, v_pref_m_s in ((0.1, 3.0), (0.25, 2.0)):
        with pytest.raises(DiscountError) as refused:
            trained.observing(stepping(SMOKE, dt_s, v_pref_m_s))
        line = str(refused.value)
        assert "\n" not in line and str(trained.checkpoint) in line
        assert "trained with Δt = 0.25 s and v_pref = 3.0 m/s" in line
        assert f"not the Δt = {dt_s} s and v_pref = {v_pref_m_s} m/s asked for" in line


def test_an_evaluation_of_another_time_step_is_refused_before_anything_is_written(
    kluuvi_dataset: Dataset, tmp_path: Path
) -> None:
    data = DataSpec(kluuvi_dataset.shard_dirs, kluuvi_dataset.splits_path)
    trained, finer = saved(tmp_path, "hmp-drl", SMOKE), stepping(SMOKE, 0.1, 3.0)
    with pytest.raises(DiscountError, match=r"not the Δt = 0\.1 s"):
        evaluate(data, [Baseline("path"), trained], tmp_path / "eval", finer, split=None, progress=False)
    assert not (tmp_path / "eval").exists()
    # Run outside an evaluation (as ``hmp render`` runs it), the policy refuses the env at its first step.
    env = CrowdNavEnv(kluuvi_dataset, finer)
    env.reset(seed=0, options={"episode": kluuvi_dataset.episode_ids()[0]})
    with pytest.raises(DiscountError, match=r"trained with Δt = 0\.25 s"):
        trained.make().act(env)


def test_a_model_saves_its_gamma_with_the_time_step_and_preferred_speed(tmp_path: Path) -> None:
    path = saved(tmp_path, "sarl", stepping(SMOKE, 0.1, 2.0)).checkpoint
    held = torch.load(path, weights_only=True)
    assert (held["gamma"], held["dt_s"], held["v_pref_m_s"]) == (0.99, 0.1, 2.0)
    assert load_model(path).discount == Discount(0.99, 0.1, 2.0)


def test_a_model_saved_before_its_step_was_takes_it_from_its_config_or_the_paper(tmp_path: Path) -> None:
    path = saved(tmp_path, "hmp-drl", stepping(SMOKE, 0.1, 2.0)).checkpoint
    old = torch.load(path, weights_only=True)
    del old["dt_s"], old["v_pref_m_s"]
    torch.save(old, path)
    assert load_model(path).discount == Discount(0.99, 0.1, 2.0)
    del old["config"]  # before files held their config: every network shipped then had the paper's step
    torch.save(old, path)
    assert load_model(path).discount == Discount(0.99, 0.25, 3.0)


@pytest.mark.parametrize("name", shipped_names())
def test_the_shipped_networks_load_with_the_step_their_records_say_they_were_trained_with(name: str) -> None:
    path = SHIPPED / f"{name}.pt"
    held = torch.load(path, weights_only=True)
    trained = json.loads((SHIPPED / f"{name}.json").read_text())["config"]
    step = Discount(trained["train"]["gamma"], trained["crowd"]["dt_s"], trained["robot"]["v_pref_m_s"])
    assert load_model(path).discount == step
    if "dt_s" in held:  # saved since the step is kept beside gamma; the older ones take it from their config
        assert (held["dt_s"], held["v_pref_m_s"]) == (step.dt_s, step.v_pref_m_s)


def test_the_committed_tables_are_the_shipped_weights_on_their_splits() -> None:
    """Every committed evaluation under ``reports/reproduced/`` was made by the shipped weights, on the splits
    its networks were trained on (a left-out city's table: those of the network that never saw it).
    ``make reproduce`` resumes from these records, and refuses, after its training, a folder made on other
    splits."""
    folders = sorted(p.parent for p in (SHIPPED.parent / "reproduced").glob("*/evaluation.json"))
    for folder in folders:
        splits = json.loads((folder / "evaluation.json").read_text())["splits_sha256"]
        scenario, agents, _ = folder.name.rsplit("-", 2)  # <scenario>-<N>-agents: scenario_folder's
        left_out = Scenario(scenario, int(agents)).network
        for name, identity in json.loads((folder / "policies.json").read_text()).items():
            if (SHIPPED / f"{name}.json").is_file():
                about = json.loads((SHIPPED / f"{name}.json").read_text())
                assert identity == about["sha256"], f"{folder}: {name} is not the shipped weights"
                if left_out in (None, name):
                    assert splits == about["dataset"]["splits_sha256"], f"{folder}: not {name}'s splits"


def test_a_shipped_network_is_named_by_its_name_and_a_model_by_its_path(tmp_path: Path) -> None:
    """``hmp-drl`` is ``reports/models/hmp-drl.pt``; ``runs/x/best.pt`` is a policy named ``best``."""
    shipped = policy_source("hmp-drl")
    assert isinstance(shipped, TrainedPolicy) and shipped.name == "hmp-drl"
    assert shipped.checkpoint == SHIPPED / "hmp-drl.pt"
    copy = tmp_path / "kept.pt"
    copy.write_bytes((SHIPPED / "hmp-drl.pt").read_bytes())
    by_path = policy_source(str(copy))
    assert isinstance(by_path, TrainedPolicy) and (by_path.name, by_path.checkpoint) == ("kept", copy)
    assert isinstance(policy_source("orca"), Baseline)
    with pytest.raises(EvaluationError, match=r"a shipped network .*hmp-drl"):
        policy_source("no-such-network")
