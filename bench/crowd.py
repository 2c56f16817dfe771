"""The crowd on real maps: agents facing a wall, stalled agents, agents placed per spawn and the time to plan
a route, for routing "straight" and "path", at 12 and 3 agents per spawn, in one run.

On the Helsinki dataset's 200 m maps (``make dataset CITY=helsinki`` first): every fourth episode (20 of
84) with the robot driving its A* path at 3 m/s (0.75 m a step) until its goal, the crowd spawning ahead of
it every 80 steps; the same crowd seed per episode for every setting. "before" is the first spawn (one
batch of 64 tries per agent, routing "straight"). The first spawns of all 84 episodes are counted apart:
dense blocks are where a spawn fails to fill.

Usage: ``.venv/bin/python bench/crowd.py [--episodes 20]``
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely

from hmp.sim.crowd import Crowd, CrowdConfig
from hmp.sim.obstacles import StaticObstacles
from pipeline.frozen.dataset import Dataset, EpisodeRecord, cell_to_metres

STALL_SPEED_M_S = 0.1
"""An agent moving slower than this is standing still."""
STALL_STEPS = 20
"""Standing still for this many steps (5 s) in a row, alive and so not at its goal, is a stall."""
ROBOT_STEP_M = 0.75
"""The robot's advance per 0.25 s step along its A* path (3 m/s)."""


@dataclass
class Tally:
    """What one setting's runs add up to."""

    agents: int = 0
    facing_wall: int = 0
    """Agents with a building on the straight line from their start to their goal."""
    heading_blocked: int = 0
    """Agents with a building on the straight line to the point they first head for."""
    unreachable: int = 0
    """Agents whose goal no route reaches from their start (routing "path" places none such)."""
    stalled: int = 0
    arrived: int = 0
    spawns: int = 0
    short_spawns: int = 0
    """Spawns placing fewer agents than configured."""
    placed_share: list[float] = field(default_factory=list)
    spawn_ms: list[float] = field(default_factory=list)
    """Wall time of each spawn call per agent placed."""
    plan_ms: list[float] = field(default_factory=list)
    """Time to plan one spawned agent's route again on the map's (built) routing grid."""
    step_ms: list[float] = field(default_factory=list)
    replanned: int = 0
    """Routes planned again on the way (a building came between an agent and its next waypoint)."""


def robot_drive(episode: EpisodeRecord) -> tuple[np.ndarray, np.ndarray]:
    """The robot's positions along its A* path at 0.75 m a step until its goal, and the goal."""
    grid, res = episode.map.occupied, episode.map.resolution_m
    path = np.column_stack(cell_to_metres(episode.path[:, 0], episode.path[:, 1], grid.shape[0], res))
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    at = np.minimum(np.arange(int(np.ceil(along[-1] / ROBOT_STEP_M)) + 1) * ROBOT_STEP_M, along[-1])
    return np.column_stack([np.interp(at, along, path[:, 0]), np.interp(at, along, path[:, 1])]), path[-1]


def blocked(union: shapely.Geometry, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Whether the segment from each start to its end meets an obstacle."""
    if len(starts) == 0:
        return np.zeros(0, dtype=bool)
    lines = shapely.linestrings(np.stack([starts, ends], axis=1))
    return shapely.intersects(union, lines)


def run_episode(
    crowd: Crowd, union: shapely.Geometry, robot: np.ndarray, goal: np.ndarray, tally: Tally, plan: bool
) -> None:
    """Drive the robot, spawn and step the crowd, and add what the agents did to ``tally``."""
    configured = sum(crowd.config.per_spawn(k) for k in crowd.placed)
    still: dict[int, int] = {}  # steps in a row below the stall speed, per living agent
    stalled: set[int] = set()
    for position in robot:
        if crowd.spawn_due:
            began = time.perf_counter()
            count = crowd.spawn(position, goal)
            elapsed = 1000 * (time.perf_counter() - began)
            tally.spawns += 1
            tally.short_spawns += int(count < configured)
            tally.placed_share.append(count / configured if configured else 1.0)
            if count:
                tally.spawn_ms.append(elapsed / count)
            new = slice(len(crowd) - count, len(crowd))
            starts, goals, targets = crowd.positions[new], crowd.goals[new], crowd.targets[new]
            tally.agents += count
            tally.facing_wall += int(blocked(union, starts, goals).sum())
            tally.heading_blocked += int(blocked(union, starts, targets).sum())
            reachable = crowd.obstacles.routing.reachable(starts, goals, crowd.radii[new])
            tally.unreachable += int((~reachable).sum())
            if plan:
                routing = crowd.obstacles.routing
                for start, end, radius in zip(starts, goals, crowd.radii[new], strict=True):
                    began = time.perf_counter()
                    routing.route(start, end, float(radius))
                    tally.plan_ms.append(1000 * (time.perf_counter() - began))
        before = dict(zip(crowd.ids.tolist(), crowd.ages.tolist(), strict=True))
        began = time.perf_counter()
        crowd.step()
        tally.step_ms.append(1000 * (time.perf_counter() - began))
        alive = set(crowd.ids.tolist())
        tally.arrived += sum(
            1 for i, age in before.items() if i not in alive and age + 1 < crowd.config.lifetime_steps
        )
        speeds = np.linalg.norm(crowd.velocities, axis=1)
        for agent, speed in zip(crowd.ids.tolist(), speeds.tolist(), strict=True):
            still[agent] = still.get(agent, 0) + 1 if speed < STALL_SPEED_M_S else 0
            if still[agent] >= STALL_STEPS:
                stalled.add(agent)
    tally.stalled += len(stalled)
    tally.replanned += crowd.replanned


def maps(
    episodes: list[EpisodeRecord], built: dict[str, StaticObstacles]
) -> Iterator[tuple[EpisodeRecord, StaticObstacles]]:
    """Each episode with its map's obstacles, built once per map (kept in ``built``)."""
    for episode in episodes:
        key = episode.map.map_id
        if key not in built:
            built[key] = StaticObstacles.from_grid(episode.map.occupied, episode.map.resolution_m)
        yield episode, built[key]


def settings(per_type: int) -> dict[str, CrowdConfig]:
    base = CrowdConfig(adults_per_spawn=per_type, bicycles_per_spawn=per_type, children_per_spawn=per_type)
    return {
        "before": dataclasses.replace(base, routing="straight", spawn_tries=64),
        "straight": dataclasses.replace(base, routing="straight"),
        "path": dataclasses.replace(base, routing="path"),
    }


def percent(part: int, whole: int) -> str:
    return f"{100 * part / max(whole, 1):.1f} %"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--shards", type=Path, default=Path("data/helsinki/shards"))
    args = parser.parse_args()
    dataset = Dataset([args.shards])
    ids = dataset.episode_ids()
    chosen = [dataset.episode(i) for i in ids[::4][: args.episodes]]
    every = [dataset.episode(i) for i in ids]
    built: dict[str, StaticObstacles] = {}
    unions: dict[int, shapely.Geometry] = {}

    # The routing grids' build time, once per map (the spawn times below find them built).
    grid_ms = []
    for _, obstacles in maps(every, built):
        if id(obstacles) not in unions:
            unions[id(obstacles)] = shapely.union_all(obstacles.polygons)
            began = time.perf_counter()
            obstacles.routing.free(0.3)  # builds the raster and one radius class's grid
            grid_ms.append(1000 * (time.perf_counter() - began))
    grid = f"routing grid per map {np.median(grid_ms):.1f} ms (median)"
    print(f"{len(chosen)} of {len(ids)} Helsinki episodes; {grid}")

    # Warm-up, left out of the tallies: the compiled kernels load on first use.
    for config in settings(4).values():
        episode, obstacles = next(maps(chosen, built))
        robot, goal = robot_drive(episode)
        run_episode(
            Crowd(config, obstacles, np.random.default_rng(0)),
            unions[id(obstacles)],
            robot[:100],
            goal,
            Tally(),
            True,
        )
    header = (
        f"{'per spawn':>9} {'setting':<9}{'agents':>7}{'facing wall':>12}{'heading blocked':>16}"
        f"{'unreachable':>12}{'stalled':>9}{'arrived':>9}{'placed':>8}{'short spawns':>13}"
        f"{'spawn ms/agent':>15}{'plan ms':>9}{'step ms':>9}{'replans':>8}"
    )
    print(header)
    results: dict[tuple[int, str], Tally] = {}
    for per_type in (4, 1):
        for name, config in settings(per_type).items():
            tally = Tally()
            for index, (episode, obstacles) in enumerate(maps(chosen, built)):
                robot, goal = robot_drive(episode)
                crowd = Crowd(config, obstacles, np.random.default_rng(index))
                run_episode(crowd, unions[id(obstacles)], robot, goal, tally, plan=name == "path")
            results[(per_type, name)] = tally
            plan = f"{np.mean(tally.plan_ms):>9.3f}" if tally.plan_ms else f"{'':>9}"
            print(
                f"{3 * per_type:>9} {name:<9}{tally.agents:>7}{percent(tally.facing_wall, tally.agents):>12}"
                f"{percent(tally.heading_blocked, tally.agents):>16}"
                f"{percent(tally.unreachable, tally.agents):>12}{percent(tally.stalled, tally.agents):>9}"
                f"{percent(tally.arrived, tally.agents):>9}{100 * np.mean(tally.placed_share):>7.1f}%"
                f"{f'{tally.short_spawns}/{tally.spawns}':>13}{np.mean(tally.spawn_ms):>15.3f}{plan}"
                f"{np.mean(tally.step_ms):>9.3f}{tally.replanned:>8}"
            )
    for per_type in (4, 1):
        before, path = results[(per_type, "before")], results[(per_type, "path")]
        straight = results[(per_type, "straight")]
        stalls = [t.stalled / max(t.agents, 1) for t in (path, straight)]
        # Of the configured agents, the share placed with a goal they can reach.
        useful = [
            np.mean(t.placed_share) * (1 - t.unreachable / max(t.agents, 1)) for t in (before, straight, path)
        ]
        print(
            f"{3 * per_type} per spawn: stalled path / straight {stalls[0] / max(stalls[1], 1e-9):.2f}, "
            f"step path / straight {np.mean(path.step_ms) / np.mean(straight.step_ms):.2f}, placed with a "
            f"reachable goal: before {100 * useful[0]:.1f} %, straight {100 * useful[1]:.1f} %, path "
            f"{100 * useful[2]:.1f} % ({useful[2] / useful[0]:.2f}x before)"
        )
    if path.plan_ms:
        print(
            f"plan per agent: mean {np.mean(path.plan_ms):.3f} ms, median {np.median(path.plan_ms):.3f}, "
            f"p99 {np.percentile(path.plan_ms, 99):.3f}, max {np.max(path.plan_ms):.3f}"
        )

    # First spawns of every episode, 12 per spawn: before against after.
    print("first spawns of all episodes, 12 per spawn:")
    for name, config in settings(4).items():
        short, placed, none = 0, 0, 0
        for index, (episode, obstacles) in enumerate(maps(every, built)):
            robot, goal = robot_drive(episode)
            count = Crowd(config, obstacles, np.random.default_rng(index)).spawn(robot[0], goal)
            short += int(count < 12)
            none += int(count == 0)
            placed += count
        print(
            f"  {name:<9} placed {percent(placed, 12 * len(every))} of agents, {short}/{len(every)} spawns "
            f"short of 12, {none} placing none"
        )


if __name__ == "__main__":
    main()
