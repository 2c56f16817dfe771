"""Rendering a run on a small real Helsinki dataset: a GIF of several frames and a PNG of the frame size
(two panels), from the API and from ``python -m hmp render``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import pytest

from hmp.evaluation.render import render_episode
from hmp.sim.config import SimConfig
from hmp.sim.controllers import OrcaRobot
from hmp.sim.env import CrowdNavEnv
from pipeline.dataset import Dataset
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
    assert len(imageio.mimread(done.gif)) == done.frames
    assert imageio.imread(done.png).shape[:2] == (300, 600)  # overview and close-up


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
