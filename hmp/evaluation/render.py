"""Draw an episode as in the paper's figure while a policy runs it: a GIF, a final PNG and, where imageio's
ffmpeg plugin is installed, an MP4 (what is drawn: ``docs/evaluation.md``).
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import imageio.v2 as imageio
import numpy as np
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Polygon, Rectangle

from hmp.sim import checkpoints as cp
from hmp.sim.controllers import Policy
from hmp.sim.entities import AGENT_TYPES, EntityType
from hmp.sim.env import CrowdNavEnv
from hmp.sim.geometry import from_robot_frame, goal_angle
from hmp.sim.rollout import EpisodeResult, Observation, run_episode

TYPE_COLOURS = {EntityType.ADULT: "#f28e2b", EntityType.BICYCLE: "#b07aa1", EntityType.CHILD: "#edc948"}
"""Agent fill per type (orange adults, purple bicycles, yellow children), apart from path blue, robot red."""
TYPE_NAMES = {EntityType.ADULT: "adult (A)", EntityType.BICYCLE: "bicycle (B)", EntityType.CHILD: "child (C)"}
GRID_COLOURS = ListedColormap(["white", "#a0a0a0"])
"""Free white, occupied grey."""
NEAR_M = 5.0
"""The still (PNG) of an episode that did not collide is the drawn frame with the most agents this near."""
OVERVIEW_AGENT_PX = 5.0
"""Agents are drawn at least this wide in the overview, where a 0.3 m agent would be a pixel: enough to
tell the types' colours apart (the close-up keeps true sizes)."""


@dataclass(frozen=True)
class RenderResult:
    """What :func:`render_episode` wrote and how the episode ended."""

    gif: Path
    png: Path
    mp4: Path | None
    frames: int
    result: EpisodeResult
    still: int
    """Which frame the PNG is (see :func:`still_frame`)."""
    still_reason: str
    """Why, as stamped on it."""


def still_frame(near: list[int], collided: bool) -> tuple[int, str]:
    """The frame that shows an episode best, and why: a collision's own frame (the last); else the frame
    with the most agents within :data:`NEAR_M` of the robot (the first of ties), where avoiding is seen;
    else, with nobody ever near, the last."""
    if collided:
        return len(near) - 1, "the collision"
    busiest = int(np.argmax(near))
    if near[busiest] == 0:
        return len(near) - 1, "the last frame (no agent came near)"
    return busiest, f"the busiest frame: {near[busiest]} agents within {NEAR_M:g} m"


def view_box(env: CrowdNavEnv, margin_m: float = 20.0) -> tuple[float, float, float, float]:
    """``(west, east, south, north)``: the path's box plus a margin, squared, kept on the map."""
    episode = env.episode
    assert episode is not None, "reset the env first"
    height, width = episode.map.occupied.shape
    res = episode.map.resolution_m
    path = cp.path_to_metres(episode.path, height, res)
    low, high = path.min(axis=0) - margin_m, path.max(axis=0) + margin_m
    centre, half = (low + high) / 2, float(np.max(high - low)) / 2
    size = np.array([width, height]) * res
    half = min(half, float(size.min()) / 2)
    centre = np.clip(centre, half, size - half)
    return centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half


def spawn_square(env: CrowdNavEnv, robot_position: np.ndarray) -> np.ndarray:
    """``(4, 2)`` corners of the square a spawn from ``robot_position`` uses (as :meth:`Crowd.spawn`)."""
    half = env.config.crowd.spawn_square_m / 2
    angle = float(goal_angle(robot_position, env.goal))
    centre = robot_position + half * np.array([np.cos(angle), np.sin(angle)])
    corners = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    return from_robot_frame(corners, centre, angle)


def block_any(grid: np.ndarray, factor: int) -> np.ndarray:
    """Shrink a boolean grid by ``factor`` per side, a block occupied if any cell is: walls stay drawn, and
    Agg resamples ~600 px instead of 2000 px on every frame (~5× faster)."""
    if factor <= 1:
        return grid
    height, width = (grid.shape[0] // factor) * factor, (grid.shape[1] // factor) * factor
    return np.asarray(
        grid[:height, :width].reshape(height // factor, factor, width // factor, factor).any(axis=(1, 3))
    )


class Layers:
    """Everything drawn on one axes: map, plan, agents, robot, trail and spawn square."""

    def __init__(
        self,
        env: CrowdNavEnv,
        ax: Axes,
        box: tuple[float, float, float, float],
        pixels: int,
        min_diameter_m: float = 0.0,
    ):
        self.env, self.ax, self.min_diameter_m = env, ax, min_diameter_m
        ax.set_axis_off()
        self._draw_map(*box, pixels)
        ax.set_xlim(box[0], box[1])
        ax.set_ylim(box[2], box[3])
        ax.set_aspect("equal")
        self.path = self._draw_plan()
        self.agents = EllipseCollection(
            [], [], [], units="xy", offsets=np.empty((0, 2)), offset_transform=ax.transData, zorder=4
        )
        ax.add_collection(self.agents)
        radius = env.config.robot.radius_m
        self.robot = Circle((0, 0), radius, facecolor="#e15759", edgecolor="black", lw=0.8, zorder=6)
        ax.add_patch(self.robot)
        (self.trail,) = ax.plot([], [], color="#e15759", lw=1.2, zorder=5)
        self.square = Polygon(np.zeros((4, 2)), closed=True, fill=False, ls=":", lw=0.8, ec="#555555")
        ax.add_patch(self.square)

    def _draw_map(self, west: float, east: float, south: float, north: float, pixels: int) -> None:
        episode = self.env.episode
        assert episode is not None
        grid, res = episode.map.occupied, episode.map.resolution_m
        height, width = grid.shape
        col0, col1 = max(int(west / res), 0), min(int(np.ceil(east / res)), width)
        row0, row1 = max(int(height - np.ceil(north / res)), 0), min(int(height - south / res), height)
        factor = max(1, (col1 - col0) // pixels)
        row1, col1 = row0 + (row1 - row0) // factor * factor, col0 + (col1 - col0) // factor * factor
        crop = block_any(grid[row0:row1, col0:col1], factor)
        extent = (col0 * res, col1 * res, (height - row1) * res, (height - row0) * res)
        self.ax.imshow(crop, cmap=GRID_COLOURS, vmin=0, vmax=1, extent=extent, interpolation="nearest")

    def _draw_plan(self) -> np.ndarray:
        env, ax = self.env, self.ax
        episode = env.episode
        assert episode is not None
        path = cp.path_to_metres(episode.path, episode.map.occupied.shape[0], episode.map.resolution_m)
        ax.plot(path[:, 0], path[:, 1], color="#4e79a7", lw=1.5, zorder=2)
        self.checkpoints = []
        for centre in env.checkpoints.centres:
            circle = Circle(
                tuple(centre), env.checkpoints.radius_m, fill=False, ec="#59a14f", ls="--", lw=1.2, zorder=3
            )
            ax.add_patch(circle)
            self.checkpoints.append(circle)
        ax.plot(*path[0], marker="s", color="#4e79a7", ms=6, zorder=3)
        ax.plot(*env.goal, marker="*", color="#59a14f", mec="black", ms=12, zorder=3)
        return path

    def update(self, history: np.ndarray, spawned_from: np.ndarray) -> None:
        env = self.env
        crowd = env.crowd
        diameters = np.maximum(2 * np.asarray(crowd.radii), self.min_diameter_m)
        self.agents.set_offsets(np.asarray(crowd.positions).reshape(-1, 2))
        self.agents.set_widths(diameters)  # in data units (units="xy"): true sizes
        self.agents.set_heights(diameters)
        self.agents.set_angles(np.zeros(len(diameters)))
        self.agents.set_facecolor([TYPE_COLOURS[EntityType(int(k))] for k in crowd.types])
        self.agents.set_edgecolor("black")
        self.agents.set_linewidth(0.5)
        self.robot.center = tuple(env.robot.position)
        self.trail.set_data(history[:, 0], history[:, 1])
        self.square.set_xy(spawn_square(env, spawned_from))
        for index, circle in enumerate(self.checkpoints):
            if env.visited[index]:
                circle.set_facecolor("#59a14f33")
                circle.set_fill(True)


class Scene:
    """One figure for a whole episode: the overview left, a close-up that follows the robot right.

    At a 200 m map's scale an agent is a pixel or two, so the close-up (``close_up_m`` square around the
    robot, true sizes) is where avoidance can be seen; the overview shows the plan and the spawn squares.
    """

    def __init__(
        self, env: CrowdNavEnv, size_px: int = 600, margin_m: float = 20.0, close_up_m: float = 30.0
    ):
        self.env = env
        self.size_px = size_px
        self.close_up_m = close_up_m
        dpi = 100
        self.figure = Figure(figsize=(2 * size_px / dpi, size_px / dpi), dpi=dpi)
        self.canvas = FigureCanvasAgg(self.figure)
        box = view_box(env, margin_m)
        overview_m_per_px = (box[1] - box[0]) / size_px
        self.overview = Layers(env, self.figure.add_axes((0.0, 0.0, 0.5, 1.0)), box, size_px,
                               OVERVIEW_AGENT_PX * overview_m_per_px)  # fmt: skip
        close = self.figure.add_axes((0.5, 0.0, 0.5, 1.0))
        self.close_up = Layers(env, close, box, int(size_px * (box[1] - box[0]) / close_up_m))
        close.add_patch(Rectangle((0, 0), 1, 1, transform=close.transAxes, fill=False, ec="black", lw=1.5))
        self.title = self.overview.ax.text(
            0.01,
            0.99,
            "",
            transform=self.overview.ax.transAxes,
            va="top",
            fontsize=8,
            zorder=7,
            bbox={"fc": "white", "ec": "none", "alpha": 0.85},
        )
        self._legend(close)
        self.history: list[np.ndarray] = [env.robot.position]
        self.spawned_from = env.robot.position

    def _legend(self, ax: Axes) -> None:
        handles: list[Artist] = [
            Patch(fc=TYPE_COLOURS[kind], ec="black", label=TYPE_NAMES[kind]) for kind in AGENT_TYPES
        ]
        handles += [
            Patch(fc="#e15759", ec="black", label="robot"),
            Line2D([], [], color="#4e79a7", marker="s", ms=5, ls="", label="start"),
            Line2D([], [], color="#59a14f", marker="*", mec="black", ms=9, ls="", label="goal"),
            Line2D([], [], color="#4e79a7", label="A* path"),
            Line2D([], [], color="#59a14f", ls="--", label="checkpoint"),
            Line2D([], [], color="#555555", ls=":", label="spawn square"),
        ]
        ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.85)

    def note_step(self) -> None:
        """Record the robot's new position (and where the crowd spawned from) after an env step."""
        position = self.env.robot.position
        self.history.append(position)
        crowd = self.env.crowd
        if crowd.steps % crowd.config.spawn_period_steps == 0:  # it spawned at the step's end point
            self.spawned_from = position

    def agents_near(self) -> int:
        """Agents within :data:`NEAR_M` of the robot now."""
        positions = np.asarray(self.env.crowd.positions).reshape(-1, 2)
        return int((np.linalg.norm(positions - self.env.robot.position, axis=1) < NEAR_M).sum())

    def frame(self, status: str = "") -> np.ndarray:
        """The current state as ``(size, 2 · size, 3)`` uint8 pixels."""
        env = self.env
        history = np.array(self.history)
        for layers in (self.overview, self.close_up):
            layers.update(history, self.spawned_from)
        x, y = env.robot.position
        half = self.close_up_m / 2
        self.close_up.ax.set_xlim(x - half, x + half)
        self.close_up.ax.set_ylim(y - half, y + half)
        assert env.episode is not None
        self.title.set_text(f"{env.episode.episode_id}  t = {env.steps * env.dt_s:5.1f} s  {status}")
        self.canvas.draw()
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()


def has_ffmpeg() -> bool:
    """Whether imageio's ffmpeg plugin is installed (the only way an MP4 is written)."""
    return importlib.util.find_spec("imageio_ffmpeg") is not None


@dataclass
class Filmstrip:
    """An :class:`~hmp.sim.rollout.Observer` that draws the start, every ``every``-th step and the last."""

    size_px: int
    every: int
    frames: list[np.ndarray] = field(default_factory=list)
    near: list[int] = field(default_factory=list)
    """Per frame: agents within :data:`NEAR_M` of the robot."""
    scene: Scene | None = None

    def started(self, env: CrowdNavEnv, observation: Observation) -> None:
        self.scene = Scene(env, self.size_px)
        self.frames, self.near = [self.scene.frame()], [self.scene.agents_near()]

    def stepped(
        self, env: CrowdNavEnv, observation: Observation, reward: float, info: dict[str, Any], done: bool
    ) -> None:
        assert self.scene is not None, "started() comes first"
        self.scene.note_step()
        if done or env.steps % self.every == 0:
            self.frames.append(self.scene.frame(f"{info['outcome']} {info['hit'] or ''}" if done else ""))
            self.near.append(self.scene.agents_near())


def stamped(frame: np.ndarray, text: str) -> np.ndarray:
    """``frame`` with ``text`` on a white band along its bottom edge: what the still is."""
    out = frame.copy()
    band = max(14, frame.shape[0] // 30)
    out[-band:] = 255
    cv2.putText(out, text, (4, frame.shape[0] - band // 4), cv2.FONT_HERSHEY_SIMPLEX, band / 36, (0, 0, 0), 1,
                cv2.LINE_AA)  # fmt: skip
    return out


def render_episode(
    env: CrowdNavEnv,
    policy: Policy,
    episode_id: str,
    out: Path,
    seed: int = 0,
    every: int = 4,
    size_px: int = 600,
    frame_ms: int = 100,
) -> RenderResult:
    """Run ``policy`` on one episode, drawing every ``every``-th step and the last; write GIF, PNG (, MP4).

    ``out`` names the GIF; the PNG (the still of :func:`still_frame`, with why stamped on it) and MP4 take
    its stem.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    film = Filmstrip(size_px, every)
    result = run_episode(env, policy, episode_id, seed, film)
    frames: list[Any] = list(film.frames)
    gif, png = out.with_suffix(".gif"), out.with_suffix(".png")
    imageio.mimwrite(gif, frames, duration=frame_ms, loop=0)
    still, reason = still_frame(film.near, result.outcome == "collision")
    imageio.imwrite(png, stamped(frames[still], f"still: {reason}"))
    mp4 = None
    if has_ffmpeg():
        mp4 = out.with_suffix(".mp4")
        imageio.mimwrite(mp4, frames, fps=1000 / frame_ms, macro_block_size=8)
    return RenderResult(gif, png, mp4, len(frames), result, still, reason)
