"""Rendering a run on a small real Helsinki dataset: a GIF of several frames and a PNG of the frame size
(two panels), from the API and from ``python -m hmp render``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import pytest

from hmp.evaluation.render import OVERVIEW_AGENT_PX, Scene, render_episode, still_frame
from hmp.sim.config import SimConfig
from hmp.sim.controllers import OrcaRobot
from hmp.sim.env import CrowdNavEnv
from pipeline.frozen.dataset import Dataset
from pipeline.jobs.runner import Pipeline
from pipeline.recipe import load_recipe
from pipeline.stages import all_stages
from tests.conftest import kluuvi_recipe

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("render")
    pipeline = Pipeline(load_recipe(kluuvi_recipe(tmp)), all_stages(), tmp / "data")
    assert all(not r.failed for r in pipeline.run(jobs=2, progress=False))
    return tmp / "data" / "kluuvi" / "shards"


def test_render_writes_a_gif_of_many_frames_and_a_png_of_the_frame_size(shards: Path, tmp_path: Path) -> None:
    dataset = Dataset([shards])
    env = CrowdNavEnv(dataset, SimConfig())
    done = render_episode(env, OrcaRobot(), dataset.episode_ids()[0], tmp_path / "ep.gif", size_px=300)
    assert done.gif.exists() and done.png.exists() and done.frames > 1
    frames = imageio.mimread(done.gif)
    assert len(frames) == done.frames
    still = imageio.imread(done.png)
    assert still.shape[:2] == (300, 600)  # overview and close-up
    # The still is the busiest frame, not the last (the ORCA robot meets agents on the way), and says so.
    assert done.result.outcome != "collision" and 0 < done.still < done.frames - 1
    assert done.still_reason.startswith("the busiest frame: ") and "agents within 5 m" in done.still_reason
    band = still.shape[0] // 30
    assert (still[-band:] < 128).any() and (still[-band:] > 250).mean() > 0.8  # dark text on a white band


def test_the_still_is_a_collision_or_the_busiest_frame() -> None:
    assert still_frame([0, 2, 5, 5, 1], collided=False) == (2, "the busiest frame: 5 agents within 5 m")
    assert still_frame([0, 2, 5, 1], collided=True) == (3, "the collision")
    assert still_frame([0, 0, 0], collided=False) == (2, "the last frame (no agent came near)")


def test_the_legend_names_start_and_goal_and_the_overviews_agents_are_drawn_big_enough(shards: Path) -> None:
    dataset = Dataset([shards])
    env = CrowdNavEnv(dataset, SimConfig())
    env.reset(seed=0, options={"episode": dataset.episode_ids()[0]})
    scene = Scene(env, size_px=300)
    scene.frame()
    legend = scene.close_up.ax.get_legend()
    labels = [t.get_text() for t in legend.get_texts()]
    assert {"start", "goal", "robot", "A* path", "checkpoint"} <= set(labels)
    overview_px = scene.overview.ax.transData.transform([[0, 0], [1, 0]])
    px_per_m = float(overview_px[1, 0] - overview_px[0, 0])
    widths = scene.overview.agents.get_widths()  # diameters, in data units (metres)
    assert len(widths) > 0 and widths.min() * px_per_m >= OVERVIEW_AGENT_PX - 0.5
    assert scene.close_up.agents.get_widths().min() == pytest.approx(2 * min(env.crowd.radii))  # true size


def test_the_cli_renders_an_episode_and_prints_the_paths(shards: Path, tmp_path: Path) -> None:
    episode_id = Dataset([shards]).episode_ids()[0]
    out = tmp_path / "cli.gif"
    command = [sys.executable, "-m", "hmp", "render", "--data", str(shards), "--episode", episode_id]
    command += ["--policy", "path", "--out", str(out), "--config", "paper", "--size", "200"]
    run = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    printed = run.stdout.split()
    assert str(out) in printed and str(out.with_suffix(".png")) in printed
    assert imageio.imread(out.with_suffix(".png")).shape[:2] == (200, 400)


def test_the_cli_names_an_unknown_episode(shards: Path, tmp_path: Path) -> None:
    command = [sys.executable, "-m", "hmp", "render", "--data", str(shards), "--episode", "nowhere/0"]
    run = subprocess.run(
        [*command, "--out", str(tmp_path / "x.gif")], cwd=ROOT, capture_output=True, text=True
    )
    assert run.returncode == 2 and "nowhere/0" in run.stderr


def test_an_out_path_that_is_no_gif_is_refused_before_any_work(shards: Path, tmp_path: Path) -> None:
    """``--out x.jpg`` once wrote x.gif and x.png without a word: now one line, and nothing written."""
    episode_id = Dataset([shards]).episode_ids()[0]
    command = [sys.executable, "-m", "hmp", "render", "--data", str(shards), "--episode", episode_id]
    run = subprocess.run(
        [*command, "--out", str(tmp_path / "x.jpg")], cwd=ROOT, capture_output=True, text=True
    )
    assert run.returncode == 2 and "give a .gif path" in run.stderr and len(run.stderr.splitlines()) == 1
    assert list(tmp_path.iterdir()) == []
