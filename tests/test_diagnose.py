"""The learning diagnosis on the small real Helsinki dataset: V against the teacher's discounted returns,
action agreement, and stalls, pooled as written."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from hmp.__main__ import main
from hmp.data import DataSpec
from hmp.learning.config import load_config
from hmp.learning.diagnose import (
    STALL_CAUSES,
    STALL_STEPS,
    STALL_WALL_GAP_M,
    StallWatch,
    checkpoint_hidden,
    diagnose,
    read_diagnosis,
    stall_cause,
)
from hmp.learning.model import network_from
from hmp.learning.saved import save_model
from hmp.sim import checkpoints as cp
from hmp.sim.env import CrowdNavEnv
from hmp.sim.robot import RobotState
from hmp.sim.rollout import run_episode
from pipeline.base.backends import Backend
from pipeline.frozen.dataset import Dataset

SMOKE = load_config("smoke")


@pytest.fixture(scope="module")
def data(kluuvi_dataset: Dataset) -> DataSpec:
    return DataSpec(kluuvi_dataset.shard_dirs, kluuvi_dataset.splits_path)


@pytest.fixture(scope="module")
def untrained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("model") / "untrained.pt"
    save_model(path, network_from("hmp-drl"), SMOKE)
    return path


def test_the_diagnosis_pools_what_its_trials_recorded(
    data: DataSpec, untrained: Path, tmp_path: Path
) -> None:
    out = tmp_path / "diagnosis.json"
    summary = diagnose(
        data, SMOKE, untrained, out, split=None, episodes=3, crowds=2, backend=Backend(jobs=2), progress=False
    )
    written = json.loads(out.read_text())
    trials = written["trials"]
    assert summary.trials == len(trials) == 6 and {t["crowd"] for t in trials} == {0, 1}
    steps = sum(len(t["gaps"]) for t in trials)
    assert summary.teacher_steps == steps and all(
        len(t["values"]) == len(t["returns"]) == len(t["gaps"]) for t in trials
    )
    assert 0 <= summary.top1 <= summary.top3 <= 1
    assert summary.top1 == pytest.approx(sum(t["top1"] for t in trials) / steps)
    ended = [t for t in trials if t["teacher_outcome"] != "timeout"]
    errors = np.concatenate([np.subtract(t["values"], t["returns"]) for t in ended])
    assert summary.value_rmse == pytest.approx(float(np.sqrt(np.mean(errors**2))))
    assert all(g >= 0 for t in trials for g in t["gaps"])  # best minus second best
    # The teacher's last return is its last reward; a success pays 1 (the paper's R_s) at the end.
    for t in trials:
        if t["teacher_outcome"] == "success":
            assert t["returns"][-1] >= 1.0 - 1e-6
    assert sum(summary.greedy_outcomes.values()) == 6
    assert read_diagnosis(out) == summary


def test_a_robot_that_stands_still_in_an_empty_street_stalls(data: DataSpec) -> None:
    empty = dataclasses.replace(
        SMOKE,
        crowd=dataclasses.replace(
            SMOKE.crowd, adults_per_spawn=0, bicycles_per_spawn=0, children_per_spawn=0
        ),
    )
    env = CrowdNavEnv(data.open(), empty)

    class Stand:
        def act(self, env: CrowdNavEnv) -> int:
            return 0  # stop

    class Drive:
        def act(self, env: CrowdNavEnv) -> int:
            return len(env.actions) - 1  # full speed

    episode = data.open().episode_ids()[0]
    watch = StallWatch()
    result = run_episode(env, Stand(), episode, 0, watch)
    assert result.outcome == "timeout" and watch.longest == result.steps >= STALL_STEPS
    assert watch.longest_cause in STALL_CAUSES and watch.stall == watch.longest_cause
    run_episode(env, Drive(), episode, 0, watch)
    assert watch.longest == 0 and watch.longest_cause is None and watch.stall is None


def test_a_stall_is_put_down_to_a_checkpoints_edge_a_wall_or_the_open(data: DataSpec) -> None:
    env = CrowdNavEnv(data.open(), SMOKE)
    env.reset(seed=0, options={"episode": data.open().episode_ids()[0]})
    radius = env.config.robot.radius_m
    ys, xs = np.mgrid[0:200:0.25, 0:200:0.25]
    points = np.stack([xs.ravel(), ys.ravel()], axis=-1)
    gap = env.field.clearance(points) - radius
    centre, r_cp = env.checkpoints.centres[0], env.checkpoints.radius_m
    to_centre = np.linalg.norm(points - centre, axis=1)

    def cause_at(point: np.ndarray) -> str:
        env.robot = RobotState(float(point[0]), float(point[1]), 0.0)
        return stall_cause(env)

    edge = (to_centre > r_cp + 0.2) & (to_centre < r_cp + 0.5) & (gap > 1.0)  # a step enters it
    wall = (gap > 0.02) & (gap < STALL_WALL_GAP_M - 0.02) & (to_centre > r_cp + 5)
    open_ = (gap > 1.0) & (to_centre > r_cp + 5)
    assert edge.any() and wall.any() and open_.any()
    assert cause_at(points[np.flatnonzero(edge)[0]]) == "checkpoint edge"
    assert cause_at(points[np.flatnonzero(wall)[0]]) == "wall"
    assert cause_at(points[np.flatnonzero(open_)[0]]) == "open"
    env.visited[0] = True  # a visited checkpoint pays nothing: its edge is the open
    assert cause_at(points[np.flatnonzero(edge)[0]]) == "open"
    # At the edge of a checkpoint that lies beyond a wall 0.05 m ahead, every entering step collides.
    at_wall = points[np.flatnonzero((gap > 0.04) & (gap < 0.06))[0]]
    env.robot = RobotState(float(at_wall[0]), float(at_wall[1]), 0.0)
    steps = np.array([[0.05, 0], [-0.05, 0], [0, 0.05], [0, -0.05]])
    uphill = steps[np.argmax(env.field.clearance(at_wall + steps))] / 0.05  # away from the wall
    beyond = at_wall - uphill * (r_cp + 0.3)
    env.checkpoints, env.visited = (
        dataclasses.replace(env.checkpoints, centres=beyond[None]),
        np.zeros(1, bool),
    )
    look = env.lookahead()
    enters = cp.visit(env.checkpoints, env.visited, look.scene.robot_position).entered
    assert enters.any() and look.collision[enters].all()
    assert stall_cause(env) == "wall"
    assert checkpoint_hidden(env)  # the drive to it goes through the wall
    clear = points[np.flatnonzero(gap > 3.0)[0]]  # 3 m of free space all round
    env.robot = RobotState(float(clear[0]), float(clear[1]), 0.0)
    ahead = clear + np.array([r_cp + 2.5, 0.0])
    env.checkpoints = dataclasses.replace(env.checkpoints, centres=ahead[None])
    assert not checkpoint_hidden(env)
    env.checkpoints = dataclasses.replace(env.checkpoints, centres=clear[None])
    assert not checkpoint_hidden(env)  # inside it: nothing to drive to


def test_the_command_line_prints_and_writes_the_diagnosis(
    data: DataSpec, untrained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "d.json"
    argv = ["diagnose", "--data", *map(str, data.shards), "--splits", str(data.splits), "--split", "test"]
    assert (
        main([*argv, "--checkpoint", str(untrained), "--config", "smoke", "--out", str(out), "--jobs", "1"])
        == 0
    )
    printed = capsys.readouterr().out
    assert "V against the discounted return: RMSE" in printed and "top-1" in printed and str(out) in printed
    assert read_diagnosis(out).trials == len(data.open().episode_ids("test"))
