"""Rendering a run on a small real Helsinki dataset: a GIF of several frames and a PNG of the frame size
(two panels over a caption band), from the API and from ``python -m hmp render``; what is drawn where, read
back from the pixels and from the renderer's own transforms."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest
from matplotlib.axes import Axes

from hmp.__main__ import parser, render_env
from hmp.evaluation.render import (
    CAPTION_PX,
    LEGEND_PX,
    OVERVIEW_AGENT_PX,
    Scene,
    render_episode,
    render_still,
    scale_length_m,
    still_frame,
)
from hmp.learning.config import load_config
from hmp.sim import checkpoints as cp
from hmp.sim.config import SimConfig
from hmp.sim.controllers import OrcaRobot
from hmp.sim.env import CrowdNavEnv
from pipeline.frozen.dataset import Dataset
from pipeline.jobs.runner import Pipeline
from pipeline.recipe import load_recipe
from pipeline.stages import all_stages
from tests.conftest import kluuvi_recipe

ROOT = Path(__file__).resolve().parent.parent
EDGE_PX = 10
"""The least room the overview leaves between anything it draws and its edges (its margin is ≥ 30 px)."""
SCENE_COLOURS = {
    "robot": (225, 87, 89),
    "goal and checkpoints": (89, 161, 79),
    "start and path": (78, 121, 167),
    "adult": (242, 142, 43),
    "bicycle": (176, 122, 161),
    "child": (237, 201, 72),
}
"""The fills and strokes of what the overview draws, as RGB pixels (render.py's colours)."""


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
    assert still.shape[:2] == (300 + CAPTION_PX, 600 + LEGEND_PX)  # two panels, the legend, the caption
    # The still is the busiest frame, not the last (the ORCA robot meets agents on the way), and says so.
    assert done.result.outcome != "collision" and 0 < done.still < done.frames - 1
    assert done.still_reason.startswith("the busiest frame: ") and "agents within 5 m" in done.still_reason
    band = still[300:]
    assert (band < 128).any() and (band > 250).mean() > 0.8  # dark text on a white band
    # The still alone, as pictures of many episodes draw it: the same pixels from one frame drawn.
    alone, result, reason = render_still(env, OrcaRobot(), dataset.episode_ids()[0], size_px=300)
    assert result == done.result and reason == done.still_reason and np.array_equal(alone, still)


def test_the_still_is_a_failure_s_end_or_the_busiest_frame() -> None:
    assert still_frame([0, 2, 5, 5, 1], "success") == (2, "the busiest frame: 5 agents within 5 m")
    assert still_frame([0, 2, 5, 1], "collision") == (3, "the collision")
    assert still_frame([0, 2, 5, 1], "timeout") == (3, "where the time ran out")
    assert still_frame([0, 0, 0], "success") == (2, "the last frame (no agent came near)")


def test_the_legend_names_start_and_goal_and_the_overviews_agents_are_drawn_big_enough(shards: Path) -> None:
    dataset = Dataset([shards])
    env = CrowdNavEnv(dataset, SimConfig())
    env.reset(seed=0, options={"episode": dataset.episode_ids()[0]})
    scene = Scene(env, size_px=300)
    scene.frame()
    labels = [t.get_text() for t in scene.legend.get_texts()]
    assert {"start", "goal", "robot", "A* path"} <= set(labels)
    overview_px = scene.overview.ax.transData.transform([[0, 0], [1, 0]])
    px_per_m = float(overview_px[1, 0] - overview_px[0, 0])
    widths = scene.overview.agents.get_widths()  # diameters, in data units (metres)
    assert len(widths) > 0 and widths.min() * px_per_m >= OVERVIEW_AGENT_PX - 0.5
    assert 2 * scene.overview.robot.get_radius() * px_per_m >= OVERVIEW_AGENT_PX - 0.5
    assert scene.close_up.agents.get_widths().min() == pytest.approx(2 * min(env.crowd.radii))  # true size


def episode_with_its_goal_at_the_map_edge(env: CrowdNavEnv, dataset: Dataset) -> str:
    """The episode whose goal lies nearest its map's edge (about 1 m on Kluuvi's maps), where a view kept on
    the map cut the goal star, and the robot arriving at it, in half."""

    def gap_m(episode_id: str) -> float:
        env.reset(seed=0, options={"episode": episode_id})
        assert env.episode is not None
        height, width = env.episode.map.occupied.shape
        size = np.array([width, height]) * env.episode.map.resolution_m
        return float(np.min(np.concatenate([env.goal, size - env.goal])))

    nearest = min(dataset.episode_ids(), key=gap_m)
    assert gap_m(nearest) < 2.0  # the case is real
    return nearest


def colour_rows_cols(panel: np.ndarray, rgb: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of ``panel``'s pixels of colour ``rgb`` (GIF palettes shift a colour a little)."""
    return np.nonzero(np.abs(panel.astype(int) - np.array(rgb)).max(axis=2) < 12)


def test_the_overview_draws_robot_agents_start_goal_and_checkpoints_inside_it_with_a_margin(
    shards: Path, tmp_path: Path
) -> None:
    """Read from the pixels of the last frame (the robot at the goal) and of the still: every pixel of a
    scene colour lies at least EDGE_PX inside the overview, and none is in the caption band below it."""
    dataset = Dataset([shards])
    env = CrowdNavEnv(dataset, SimConfig())
    episode_id = episode_with_its_goal_at_the_map_edge(env, dataset)
    done = render_episode(env, OrcaRobot(), episode_id, tmp_path / "edge.gif", size_px=300)
    assert done.result.outcome == "success"  # the robot ends at the goal, by the map's edge
    last, still = imageio.mimread(done.gif)[-1][..., :3], imageio.imread(done.png)[..., :3]
    seen: set[str] = set()
    for frame in (last, still):
        assert frame.shape[0] > 300, "no caption band below the panels"
        for name, rgb in SCENE_COLOURS.items():
            rows, cols = colour_rows_cols(frame[:, :300], rgb)
            if len(rows) == 0:
                continue
            seen.add(name)
            assert rows.min() >= EDGE_PX and cols.min() >= EDGE_PX and cols.max() < 300 - EDGE_PX, name
            assert rows.max() < 300 - EDGE_PX, f"{name} at the overview's bottom edge or in the caption band"
    assert {"robot", "goal and checkpoints", "start and path"} <= seen
    assert seen & {"adult", "bicycle", "child"}


def test_the_overview_holds_the_plan_by_its_transform_and_caption_and_legend_are_beside_the_scene(
    shards: Path,
) -> None:
    """Where the renderer's own transform puts the plan: inside the overview's axes with a margin; the
    caption's text lies in the band below both panels and the legend right of them, over no scene."""
    dataset = Dataset([shards])
    env = CrowdNavEnv(dataset, SimConfig())
    env.reset(seed=0, options={"episode": episode_with_its_goal_at_the_map_edge(env, dataset)})
    scene = Scene(env, size_px=300)
    frame = scene.frame()
    assert env.episode is not None
    grid = env.episode.map
    path = cp.path_to_metres(env.episode.path, grid.occupied.shape[0], grid.resolution_m)
    radius = env.checkpoints.radius_m
    rings = np.concatenate([np.asarray(env.checkpoints.centres) + offset for offset in
                            ([radius, 0], [-radius, 0], [0, radius], [0, -radius])])  # fmt: skip
    drawn = np.concatenate([path[:1], np.asarray(env.goal)[None], rings, env.robot.position[None]])
    px = scene.overview.ax.transData.transform(drawn)  # display pixels, origin at the bottom left
    box = scene.overview.ax.get_window_extent()
    assert box.width == pytest.approx(300, abs=1) and box.height == pytest.approx(300, abs=1)
    assert (px[:, 0] >= box.x0 + EDGE_PX).all() and (px[:, 0] <= box.x1 - EDGE_PX).all()
    assert (px[:, 1] >= box.y0 + EDGE_PX).all() and (px[:, 1] <= box.y1 - EDGE_PX).all()
    band_px = frame.shape[0] - 300
    assert band_px > 0 and box.y0 >= band_px - 1 and scene.close_up.ax.get_window_extent().y0 >= band_px - 1
    caption = scene.caption.get_window_extent()
    assert caption.y0 >= 0 and caption.y1 <= band_px and env.episode.episode_id in scene.caption.get_text()
    assert (frame[300:] < 128).any()  # the caption's dark text, in the band
    legend = scene.legend.get_window_extent()
    assert legend.x0 >= scene.close_up.ax.get_window_extent().x1 and legend.x1 <= frame.shape[1]


def test_the_legend_tells_the_trail_and_reached_from_unreached_checkpoints_as_drawn(shards: Path) -> None:
    dataset = Dataset([shards])
    env = CrowdNavEnv(dataset, SimConfig())
    env.reset(seed=0, options={"episode": dataset.episode_ids()[0]})
    robot = OrcaRobot()
    while not env.visited.any():
        env.step(robot.act(env))
    assert not env.visited.all()
    scene = Scene(env, size_px=300)
    scene.frame()
    legend = scene.legend
    handles = dict(zip([t.get_text() for t in legend.get_texts()], legend.legend_handles, strict=True))
    assert {"robot trail", "checkpoint reached", "checkpoint to reach"} <= set(handles)
    assert handles["robot trail"].get_color() == scene.overview.trail.get_color()
    reached = scene.overview.checkpoints[int(np.argmax(env.visited))]
    unreached = scene.overview.checkpoints[int(np.argmin(env.visited))]
    assert reached.get_fill() and handles["checkpoint reached"].get_facecolor() == reached.get_facecolor()
    assert not unreached.get_fill() and not handles["checkpoint to reach"].get_fill()
    for drawn, label in ((reached, "checkpoint reached"), (unreached, "checkpoint to reach")):
        assert handles[label].get_edgecolor() == drawn.get_edgecolor()


@pytest.mark.parametrize(("view_m", "length_m"), [(30.0, 5.0), (100.0, 20.0), (7.0, 1.0), (260.0, 50.0)])
def test_a_scale_bar_is_a_round_length_near_a_fifth_of_the_view(view_m: float, length_m: float) -> None:
    assert scale_length_m(view_m) == length_m


def test_both_panels_have_a_scale_bar_as_long_as_it_says(shards: Path) -> None:
    """Its bar's drawn pixels span its label's metres at the panel's own scale, the close-up's too."""
    dataset = Dataset([shards])
    env = CrowdNavEnv(dataset, SimConfig())
    env.reset(seed=0, options={"episode": dataset.episode_ids()[0]})
    scene = Scene(env, size_px=300)
    frame = scene.frame()
    height = frame.shape[0]

    def bar_of(ax: Axes) -> tuple[float, float, float, float]:
        bars = [artist for artist in ax.artists if artist.get_gid() == "scale bar"]
        assert len(bars) == 1, "no scale bar"
        label = bars[0].txt_label.get_text()
        assert label.endswith(" m")
        metres = float(label.removesuffix(" m"))
        extent = bars[0].size_bar.get_children()[0].get_window_extent()
        ends = ax.transData.transform([[0.0, 0.0], [metres, 0.0]])
        assert extent.width == pytest.approx(ends[1, 0] - ends[0, 0], abs=1.5)
        panel = ax.get_window_extent()  # the bar sits in the panel's lower left quarter
        assert panel.x0 <= extent.x0 < extent.x1 <= panel.x0 + panel.width / 2 and extent.y0 >= panel.y0
        return metres, extent.x0, extent.x1, extent.y0

    assert bar_of(scene.close_up.ax)[0] == scale_length_m(scene.close_up_m) == 5.0
    for ax in (scene.overview.ax, scene.close_up.ax):
        _, x0, x1, y = bar_of(ax)
        row = frame[round(height - y) - 2 : round(height - y) + 2, int(x0) + 1 : int(x1) - 1]
        assert ((row < 80).all(axis=2).any(axis=0)).mean() > 0.95  # a black bar drawn across its length


def test_the_cli_renders_the_first_episode_unless_told_and_prints_the_paths(
    shards: Path, tmp_path: Path
) -> None:
    out = tmp_path / "cli.gif"
    command = [sys.executable, "-m", "hmp", "render", "--data", str(shards)]
    command += ["--policy", "path", "--out", str(out), "--config", "paper", "--size", "200"]
    run = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    printed = run.stdout.split()
    assert printed[0] == Dataset([shards]).episode_ids()[0] + ":"
    assert str(out) in printed and str(out.with_suffix(".png")) in printed
    assert imageio.imread(out.with_suffix(".png")).shape[:2] == (200 + CAPTION_PX, 400 + LEGEND_PX)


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


def test_a_network_is_rendered_as_it_was_trained_to_see_and_score(shards: Path) -> None:
    """``--config paper`` is the task; a saved network sees its checkpoints and scores its look-ahead as in
    its training (the shipped HMP-DRL: the visible aim, obstacle discomfort), as ``evaluate`` runs it."""
    common = ["render", "--data", str(shards), "--out", "x.gif", "--config", "paper"]
    network, _ = render_env(parser().parse_args([*common, "--policy", "hmp-drl"]))
    baseline, _ = render_env(parser().parse_args([*common, "--policy", "orca"]))
    assert baseline.config.checkpoints == load_config("paper").checkpoints
    assert network.config.checkpoints.aim == "visible" != baseline.config.checkpoints.aim
    assert network.config.reward.discomfort_obstacle_m == load_config("protocol").reward.discomfort_obstacle_m
    assert network.config.task == baseline.config.task  # the task itself is --config's
