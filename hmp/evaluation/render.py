"""Draw an episode as in the paper's figure while a policy runs it: a GIF, a final PNG and, where imageio's
ffmpeg plugin is installed, an MP4 (what is drawn: ``docs/evaluation.md``).
"""

from __future__ import annotations

import importlib.util
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import imageio.v2 as imageio
import numpy as np
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.legend import Legend
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Polygon, Rectangle
from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

from hmp.sim import checkpoints as cp
from hmp.sim.controllers import Policy
from hmp.sim.entities import AGENT_TYPES, EntityType
from hmp.sim.env import CrowdNavEnv
from hmp.sim.geometry import from_robot_frame, goal_angle
from hmp.sim.rollout import EpisodeResult, Observation, run_episode

TYPE_COLOURS = {EntityType.ADULT: "#f28e2b", EntityType.BICYCLE: "#b07aa1", EntityType.CHILD: "#edc948"}
"""Agent fill per type (orange adults, purple bicycles, yellow children), apart from path blue, robot red."""
TYPE_NAMES = {EntityType.ADULT: "adult (A)", EntityType.BICYCLE: "bicycle (B)", EntityType.CHILD: "child (C)"}
ROBOT_COLOUR, PATH_COLOUR, CHECKPOINT_COLOUR = "#e15759", "#4e79a7", "#59a14f"
REACHED_FILL = "#59a14f33"
"""A reached checkpoint's fill (its ring's green, see-through); one not yet reached is a ring only."""
GRID_COLOURS = ListedColormap(["white", "#a0a0a0"])
"""Free white, occupied grey."""
NEAR_M = 5.0
"""The still (PNG) of an episode that did not collide is the drawn frame with the most agents this near."""
OVERVIEW_AGENT_PX = 5.0
"""Agents and the robot are drawn at least this wide in the overview, where a 0.3 m agent would be a pixel:
enough to tell the types' colours apart (the close-up keeps true sizes)."""
OVERVIEW_MARGIN_PX = 30
"""The overview's margin around all it draws is at least this wide even on a large map: room for half the
goal star (8 px) and, in its lower left corner, the scale bar (25 px high), so it covers nothing drawn."""
CAPTION_PX = 40
"""The band below the panels holding the caption's two 8-point lines (episode and time, then outcome or why
this is the still), so that no text covers the scene."""
LEGEND_PX = 144
"""The column right of the close-up holding the legend (12 entries of 7 points fit 200 px panels), which
over the close-up hid a quarter of it. With 600 px panels a frame is 1344 × 640: whole 8 px MP4 blocks."""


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
    """Why, as written in its caption."""


@dataclass(frozen=True, eq=False)
class Moment:
    """What one frame shows of the episode, kept until its end: only then is it known where everything drawn
    went, which the overview's box must hold (:func:`view_box`)."""

    time_s: float
    robot: np.ndarray
    """``(2,)`` the robot's centre (m, map frame)."""
    trail: np.ndarray
    """``(n, 2)`` the robot's positions so far, this one last."""
    agents: np.ndarray
    """``(k, 2)`` the living agents' centres."""
    radii: np.ndarray
    types: np.ndarray
    visited: np.ndarray
    """Per checkpoint: reached yet."""
    spawn_square: np.ndarray
    """``(4, 2)`` the corners of the latest spawn's square."""
    status: str = ""
    """The outcome, on the last frame."""

    @classmethod
    def of(cls, env: CrowdNavEnv, trail: np.ndarray | None = None, spawned_from: np.ndarray | None = None,
           status: str = "") -> Moment:  # fmt: skip
        """The env as it is now; ``trail`` defaults to the robot's position alone, ``spawned_from`` to it."""
        robot = np.array(env.robot.position, dtype=float)
        crowd = env.crowd
        return cls(
            time_s=env.steps * env.dt_s,
            robot=robot,
            trail=np.array(robot[None] if trail is None else trail, dtype=float).reshape(-1, 2),
            agents=np.array(crowd.positions, dtype=float).reshape(-1, 2),
            radii=np.array(crowd.radii, dtype=float),
            types=np.array(crowd.types),
            visited=np.array(env.visited, dtype=bool),
            spawn_square=spawn_square(env, robot if spawned_from is None else spawned_from),
            status=status,
        )

    def agents_near(self) -> int:
        """Agents within :data:`NEAR_M` of the robot."""
        return int((np.linalg.norm(self.agents - self.robot, axis=1) < NEAR_M).sum())


def still_frame(near: list[int], outcome: str) -> tuple[int, str]:
    """The frame that shows an episode best, and why: a failure's end (the last frame: the collision, or
    where the time ran out, with the trail that led there); else the frame with the most agents within
    :data:`NEAR_M` of the robot (the first of ties), where avoiding is seen; else, with nobody ever near,
    the last."""
    if outcome == "collision":
        return len(near) - 1, "the collision"
    if outcome == "timeout":
        return len(near) - 1, "where the time ran out"
    busiest = int(np.argmax(near))
    if near[busiest] == 0:
        return len(near) - 1, "the last frame (no agent came near)"
    return busiest, f"the busiest frame: {near[busiest]} agents within {NEAR_M:g} m"


def drawn_points(env: CrowdNavEnv, moments: Sequence[Moment]) -> np.ndarray:
    """``(n, 2)`` points (m) whose hull is all that the overview draws of an episode: the plan (path, start,
    goal, checkpoint rings) and every moment's robot, trail and agents, each disc by its extremes."""
    episode = env.episode
    assert episode is not None, "reset the env first"
    path = cp.path_to_metres(episode.path, episode.map.occupied.shape[0], episode.map.resolution_m)
    centres = np.asarray(env.checkpoints.centres, dtype=float).reshape(-1, 2)
    discs = [(centres, np.full(len(centres), env.checkpoints.radius_m))]
    for moment in moments:
        discs.append((moment.robot[None], np.array([env.config.robot.radius_m])))
        discs.append((moment.agents, moment.radii))
    points = [path, np.asarray(env.goal, dtype=float)[None], *(m.trail for m in moments)]
    for centre, radius in discs:
        points += [centre - radius[:, None], centre + radius[:, None]]
    return np.concatenate(points)


def view_box(
    env: CrowdNavEnv, moments: Sequence[Moment] = (), margin_m: float = 20.0, size_px: int = 600
) -> tuple[float, float, float, float]:
    """``(west, east, south, north)``: a square holding :func:`drawn_points` with a margin of ``margin_m``,
    at least :data:`OVERVIEW_MARGIN_PX` of ``size_px``. It may reach past the map (drawn hatched): kept on
    the map, a path along its edge had the robot, agents and goal cut off there."""
    points = drawn_points(env, moments)
    low, high = points.min(axis=0), points.max(axis=0)
    extent = float(np.max(high - low))
    # margin / (extent + 2 margin) >= OVERVIEW_MARGIN_PX / size_px, solved for the margin
    margin = max(margin_m, OVERVIEW_MARGIN_PX * extent / max(size_px - 2 * OVERVIEW_MARGIN_PX, 1))
    centre, half = (low + high) / 2, extent / 2 + margin
    return centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half


def spawn_square(env: CrowdNavEnv, robot_position: np.ndarray) -> np.ndarray:
    """``(4, 2)`` corners of the square a spawn from ``robot_position`` uses (as :meth:`Crowd.spawn`)."""
    half = env.config.crowd.spawn_square_m / 2
    angle = float(goal_angle(robot_position, env.goal))
    centre = robot_position + half * np.array([np.cos(angle), np.sin(angle)])
    corners = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    return from_robot_frame(corners, centre, angle)


def off_map(patch: Patch) -> Patch:
    """``patch`` in the look of where a view reaches past the map: hatched, neither free nor a building (the
    simulator walls it off); the map's drawing and its legend entry alike."""
    patch.set(facecolor="#f0f0f0", edgecolor="#c8c8c8", hatch="//", linewidth=0)
    return patch


def block_any(grid: np.ndarray, factor: int) -> np.ndarray:
    """Shrink a boolean grid by ``factor`` per side, a block occupied if any cell is: walls stay drawn, and
    Agg resamples ~600 px instead of 2000 px on every frame (~5× faster)."""
    if factor <= 1:
        return grid
    height, width = (grid.shape[0] // factor) * factor, (grid.shape[1] // factor) * factor
    return np.asarray(
        grid[:height, :width].reshape(height // factor, factor, width // factor, factor).any(axis=(1, 3))
    )


def scale_length_m(view_m: float) -> float:
    """The 1, 2 or 5 × 10ⁿ metres nearest below a fifth of ``view_m``: a bar short enough for a corner."""
    target = view_m / 5
    power = 10.0 ** np.floor(np.log10(target))
    return float(max(step * power for step in (1, 2, 5) if step * power <= target))


def add_scale_bar(ax: Axes, view_m: float) -> AnchoredSizeBar:
    """A bar in ``ax``'s lower left corner as long as :func:`scale_length_m` of ``view_m`` in its data
    scale, labelled in metres; the one way both panels say their scale."""
    length = scale_length_m(view_m)
    bar = AnchoredSizeBar(ax.transData, length, f"{length:g} m", "lower left", pad=0.3, borderpad=0.4,
                          sep=2, size_vertical=0, fontproperties={"size": 7})  # fmt: skip
    bar.patch.set_alpha(0.85)
    bar.set_gid("scale bar")
    bar.set_zorder(8)
    ax.add_artist(bar)
    return bar


class Layers:
    """Everything drawn on one axes: map, plan, agents, robot, trail, spawn square and scale bar."""

    def __init__(
        self,
        env: CrowdNavEnv,
        ax: Axes,
        box: tuple[float, float, float, float],
        pixels: int,
        min_diameter_m: float = 0.0,
        view_m: float | None = None,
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
        radius = max(env.config.robot.radius_m, min_diameter_m / 2)
        self.robot = Circle((0, 0), radius, facecolor=ROBOT_COLOUR, edgecolor="black", lw=0.8, zorder=6)
        ax.add_patch(self.robot)
        (self.trail,) = ax.plot([], [], color=ROBOT_COLOUR, lw=1.2, zorder=5)
        self.square = Polygon(np.zeros((4, 2)), closed=True, fill=False, ls=":", lw=0.8, ec="#555555")
        ax.add_patch(self.square)
        self.scale_bar = add_scale_bar(ax, box[1] - box[0] if view_m is None else view_m)

    def _draw_map(self, west: float, east: float, south: float, north: float, pixels: int) -> None:
        episode = self.env.episode
        assert episode is not None
        grid, res = episode.map.occupied, episode.map.resolution_m
        height, width = grid.shape
        self.ax.add_patch(off_map(Rectangle((west, south), east - west, north - south, zorder=-1)))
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
        ax.plot(path[:, 0], path[:, 1], color=PATH_COLOUR, lw=1.5, zorder=2)
        self.checkpoints = []
        for centre in env.checkpoints.centres:
            circle = Circle(
                tuple(centre), env.checkpoints.radius_m, fill=False, ec=CHECKPOINT_COLOUR, ls="--", lw=1.2,
                zorder=3,
            )  # fmt: skip
            ax.add_patch(circle)
            self.checkpoints.append(circle)
        ax.plot(*path[0], marker="s", color=PATH_COLOUR, ms=6, zorder=3)
        ax.plot(*env.goal, marker="*", color=CHECKPOINT_COLOUR, mec="black", ms=12, zorder=3)
        return path

    def update(self, moment: Moment) -> None:
        diameters = np.maximum(2 * moment.radii, self.min_diameter_m)
        self.agents.set_offsets(moment.agents)
        self.agents.set_widths(diameters)  # in data units (units="xy"): true sizes
        self.agents.set_heights(diameters)
        self.agents.set_angles(np.zeros(len(diameters)))
        self.agents.set_facecolor([TYPE_COLOURS[EntityType(int(k))] for k in moment.types])
        self.agents.set_edgecolor("black")
        self.agents.set_linewidth(0.5)
        self.robot.center = tuple(moment.robot)
        self.trail.set_data(moment.trail[:, 0], moment.trail[:, 1])
        self.square.set_xy(moment.spawn_square)
        for circle, reached in zip(self.checkpoints, moment.visited, strict=True):
            circle.set_fill(bool(reached))
            circle.set_facecolor(REACHED_FILL if reached else "none")


class Scene:
    """One figure for a whole episode: the overview left, a close-up that follows the robot right, the
    legend in a column of :data:`LEGEND_PX` beside them and the caption in a band of :data:`CAPTION_PX`
    below, so that no text covers the scene.

    At a 200 m map's scale an agent is a pixel or two, so the close-up (``close_up_m`` square around the
    robot, true sizes) is where avoidance can be seen; the overview shows the plan and the spawn squares, in
    a box that holds everything the ``moments`` draw (the env as it is now if none are given).
    """

    def __init__(
        self,
        env: CrowdNavEnv,
        moments: Sequence[Moment] = (),
        size_px: int = 600,
        margin_m: float = 20.0,
        close_up_m: float = 30.0,
    ):
        self.env = env
        self.size_px = size_px
        self.close_up_m = close_up_m
        dpi = 100
        width_px, height_px = 2 * size_px + LEGEND_PX, size_px + CAPTION_PX
        self.figure = Figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi)
        self.canvas = FigureCanvasAgg(self.figure)
        box = view_box(env, list(moments) or [Moment.of(env)], margin_m, size_px)
        overview_m_per_px = (box[1] - box[0]) / size_px
        band, panel = CAPTION_PX / height_px, size_px / width_px
        self.overview = Layers(env, self.figure.add_axes((0.0, band, panel, 1.0 - band)), box, size_px,
                               OVERVIEW_AGENT_PX * overview_m_per_px)  # fmt: skip
        close = self.figure.add_axes((panel, band, panel, 1.0 - band))
        # The close-up's map reaches half its view past the overview's box: the robot may near the box's edge.
        half = close_up_m / 2
        close_box = (box[0] - half, box[1] + half, box[2] - half, box[3] + half)
        close_px = int(size_px * (close_box[1] - close_box[0]) / close_up_m)
        self.close_up = Layers(env, close, close_box, close_px, view_m=close_up_m)
        close.add_patch(Rectangle((0, 0), 1, 1, transform=close.transAxes, fill=False, ec="black", lw=1.5))
        self.caption = self.figure.text(4 / width_px, (CAPTION_PX - 5) / height_px, "", va="top", fontsize=8)
        self.off_map = box[0] < 0 or box[2] < 0 or box[1] > self.map_size_m[0] or box[3] > self.map_size_m[1]
        self.legend = self._legend((2 * panel, 1.0))

    @property
    def map_size_m(self) -> tuple[float, float]:
        """The map's width and height (m)."""
        episode = self.env.episode
        assert episode is not None
        height, width = episode.map.occupied.shape
        return width * episode.map.resolution_m, height * episode.map.resolution_m

    def _legend(self, corner: tuple[float, float]) -> Legend:
        """The legend of what is drawn, its upper left corner at ``corner`` (figure fraction)."""
        handles: list[Artist] = [
            Patch(fc=TYPE_COLOURS[kind], ec="black", label=TYPE_NAMES[kind]) for kind in AGENT_TYPES
        ]
        handles += [
            Patch(fc=ROBOT_COLOUR, ec="black", label="robot"),
            Line2D([], [], color=ROBOT_COLOUR, lw=1.2, label="robot trail"),
            Line2D([], [], color=PATH_COLOUR, marker="s", ms=5, ls="", label="start"),
            Line2D([], [], color=CHECKPOINT_COLOUR, marker="*", mec="black", ms=9, ls="", label="goal"),
            Line2D([], [], color=PATH_COLOUR, label="A* path"),
            Patch(fill=False, ec=CHECKPOINT_COLOUR, ls="--", label="checkpoint to reach"),
            Patch(fc=REACHED_FILL, ec=CHECKPOINT_COLOUR, ls="--", label="checkpoint reached"),
            Line2D([], [], color="#555555", ls=":", label="spawn square"),
        ]
        if self.off_map:
            handles.append(off_map(Patch(label="off the map")))
        return self.figure.legend(handles=handles, loc="upper left", bbox_to_anchor=corner, fontsize=7,
                                  frameon=False, borderaxespad=0.3)  # fmt: skip

    def frame(self, moment: Moment | None = None, note: str = "") -> np.ndarray:
        """``moment`` (the env now if none) as ``(size + CAPTION_PX, 2 · size + LEGEND_PX, 3)`` uint8 pixels,
        ``note`` on the caption's second line after the outcome."""
        env = self.env
        moment = Moment.of(env) if moment is None else moment
        for layers in (self.overview, self.close_up):
            layers.update(moment)
        x, y = moment.robot
        half = self.close_up_m / 2
        self.close_up.ax.set_xlim(x - half, x + half)
        self.close_up.ax.set_ylim(y - half, y + half)
        assert env.episode is not None
        second = "  ".join(text for text in (moment.status, note) if text)
        self.caption.set_text(f"{env.episode.episode_id}  t = {moment.time_s:5.1f} s\n{second}")
        self.canvas.draw()
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()


def has_ffmpeg() -> bool:
    """Whether imageio's ffmpeg plugin is installed (the only way an MP4 is written)."""
    return importlib.util.find_spec("imageio_ffmpeg") is not None


@dataclass
class Filmstrip:
    """An :class:`~hmp.sim.rollout.Observer` that keeps the start, every ``every``-th step and the last as
    :class:`Moment` s, to be drawn once the episode is over."""

    every: int
    moments: list[Moment] = field(default_factory=list)
    history: list[np.ndarray] = field(default_factory=list)
    """The robot's position after each step."""
    spawned_from: np.ndarray = field(default_factory=lambda: np.zeros(2))
    """Where the robot was at the latest spawn."""

    def started(self, env: CrowdNavEnv, observation: Observation) -> None:
        self.history, self.spawned_from = [env.robot.position], env.robot.position
        self.moments = [Moment.of(env, np.array(self.history), self.spawned_from)]

    def stepped(
        self, env: CrowdNavEnv, observation: Observation, reward: float, info: dict[str, Any], done: bool
    ) -> None:
        assert self.moments, "started() comes first"
        self.history.append(env.robot.position)
        crowd = env.crowd
        if crowd.steps % crowd.config.spawn_period_steps == 0:  # it spawned at the step's end point
            self.spawned_from = env.robot.position
        if done or env.steps % self.every == 0:
            status = f"{info['outcome']} {info['hit'] or ''}".strip() if done else ""
            self.moments.append(Moment.of(env, np.array(self.history), self.spawned_from, status))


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

    ``out`` names the GIF; the PNG (the still of :func:`still_frame`, with why in its caption) and MP4 take
    its stem. The frames are drawn after the run, in a box that holds all they show.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    film, scene, result = filmed(env, policy, episode_id, seed, every, size_px)
    frames: list[Any] = [scene.frame(moment) for moment in film.moments]
    gif = out.with_suffix(".gif")
    imageio.mimwrite(gif, frames, duration=frame_ms, loop=0)
    still, reason = still_frame([m.agents_near() for m in film.moments], result.outcome)
    png = out.with_suffix(".png")
    imageio.imwrite(png, scene.frame(film.moments[still], f"still: {reason}"))
    mp4 = None
    if has_ffmpeg():
        mp4 = out.with_suffix(".mp4")
        imageio.mimwrite(mp4, frames, fps=1000 / frame_ms, macro_block_size=8)
    return RenderResult(gif, png, mp4, len(frames), result, still, reason)


def render_still(
    env: CrowdNavEnv, policy: Policy, episode_id: str, seed: int = 0, every: int = 4, size_px: int = 600
) -> tuple[np.ndarray, EpisodeResult, str]:
    """:func:`render_episode`'s still alone (RGB), with the episode's result and why that frame: one frame
    drawn instead of one per ``every`` steps, for pictures of many episodes."""
    film, scene, result = filmed(env, policy, episode_id, seed, every, size_px)
    still, reason = still_frame([m.agents_near() for m in film.moments], result.outcome)
    return scene.frame(film.moments[still], f"still: {reason}"), result, reason


def filmed(
    env: CrowdNavEnv, policy: Policy, episode_id: str, seed: int, every: int, size_px: int
) -> tuple[Filmstrip, Scene, EpisodeResult]:
    """One episode run with its moments kept, and the scene that draws them."""
    film = Filmstrip(every)
    result = run_episode(env, policy, episode_id, seed, film)
    return film, Scene(env, film.moments, size_px), result
