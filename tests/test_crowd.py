"""The ORCA crowd and its obstacles: type ranges, the spawn square, spawning and leaving, determinism, the
invisible robot, agents that never enter a building of a real Helsinki map, routes round buildings, and
spawns that fill up where the square has room."""

from __future__ import annotations

import inspect
import itertools
import time

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from hmp.sim.crowd import ROUTINGS, Crowd, CrowdConfig
from hmp.sim.entities import AGENT_TYPES
from hmp.sim.geometry import to_robot_frame
from hmp.sim.obstacles import StaticObstacles, map_edge_walls, rvo_rings, trace_obstacles
from pipeline.base.tables import InvalidSetting
from pipeline.frozen.dataset import Dataset, EpisodeRecord, cell_to_metres

OPEN_SIZE = 400
OPEN_RES = 0.5
"""An open 200 m square map: nothing to avoid, room for every spawn square around its centre."""
ROBOT = np.array([100.0, 100.0])
GOAL = np.array([160.0, 135.0])


@pytest.fixture(scope="module")
def open_map() -> StaticObstacles:
    return StaticObstacles.from_grid(np.zeros((OPEN_SIZE, OPEN_SIZE), dtype=bool), OPEN_RES)


@pytest.fixture(scope="module")
def kluuvi(kluuvi_dataset: Dataset) -> Dataset:
    return kluuvi_dataset


def make_crowd(obstacles: StaticObstacles, seed: int = 0, **overrides: float | str) -> Crowd:
    return Crowd(CrowdConfig(**overrides), obstacles, np.random.default_rng(seed))


def run(crowd: Crowd, robot_positions: np.ndarray, goal: np.ndarray) -> list[np.ndarray]:
    """Step the crowd once per robot position, spawning when due; the agents' positions after each step."""
    trajectory = []
    for position in robot_positions:
        if crowd.spawn_due:
            crowd.spawn(position, goal)
        crowd.step()
        trajectory.append(crowd.positions)
    return trajectory


def cell_centres(cells: np.ndarray, height: int, resolution_m: float) -> np.ndarray:
    return np.column_stack(cell_to_metres(cells[:, 0], cells[:, 1], height, resolution_m))


def occupied_at(occupied: np.ndarray, resolution_m: float, points: np.ndarray) -> np.ndarray:
    """Whether each map-frame point lies in an occupied cell (points off the map are not)."""
    height, width = occupied.shape
    cols = np.floor(points[:, 0] / resolution_m).astype(int)
    rows = np.floor(height - points[:, 1] / resolution_m).astype(int)
    inside = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
    hit = np.zeros(len(points), dtype=bool)
    hit[inside] = occupied[rows[inside], cols[inside]]
    return hit


def test_type_ranges_overlap_so_type_is_not_read_from_size_and_speed() -> None:
    config = CrowdConfig()
    for a, b in itertools.combinations(AGENT_TYPES, 2):
        for ranges in (config.speed_range, config.radius_range):
            assert max(ranges(a)[0], ranges(b)[0]) < min(ranges(a)[1], ranges(b)[1]), (a, b, ranges)


def test_draws_stay_in_their_type_ranges(open_map: StaticObstacles) -> None:
    config = CrowdConfig()
    crowd = make_crowd(open_map, adults_per_spawn=30, bicycles_per_spawn=30, children_per_spawn=30)
    crowd.spawn(ROBOT, GOAL)
    assert len(crowd) == 90
    for kind in AGENT_TYPES:
        mine = crowd.types == kind
        assert mine.sum() == 30
        low, high = config.radius_range(kind)
        assert ((crowd.radii[mine] >= low) & (crowd.radii[mine] <= high)).all()
        low, high = config.speed_range(kind)
        assert ((crowd.preferred_speeds[mine] >= low) & (crowd.preferred_speeds[mine] <= high)).all()


@pytest.mark.parametrize("goal", [GOAL, np.array([40.0, 100.0]), np.array([100.0, 20.0]), ROBOT])
def test_start_and_goal_lie_on_opposite_edges_of_the_square_ahead_of_the_robot(
    open_map: StaticObstacles, goal: np.ndarray
) -> None:
    crowd = make_crowd(open_map)
    crowd.spawn(ROBOT, goal)
    half = CrowdConfig().spawn_square_m / 2
    # The square's frame: centre half a side ahead toward the goal, x along robot-to-goal (east if none).
    angle = np.arctan2(*(goal - ROBOT)[::-1]) if (goal != ROBOT).any() else 0.0
    centre = ROBOT + half * np.array([np.cos(angle), np.sin(angle)])
    start = to_robot_frame(crowd.positions, centre, angle)
    end = to_robot_frame(crowd.goals, centre, angle)
    assert len(crowd) == 12
    assert (np.abs(start) <= half + 1e-3).all() and (np.abs(end) <= half + 1e-3).all()
    on_edge = np.isclose(np.abs(start), half, atol=1e-3)
    assert (on_edge.sum(axis=1) >= 1).all()
    axis = np.argmax(on_edge, axis=1)
    rows = np.arange(len(axis))
    assert np.allclose(end[rows, axis], -start[rows, axis], atol=1e-3)  # the opposite edge
    assert not np.allclose(start, start[0], atol=1.0)  # spread over the square's edges, not one point


def test_twelve_agents_at_t0_and_twelve_more_every_80_steps(open_map: StaticObstacles) -> None:
    crowd = make_crowd(open_map)
    spawn_steps = []
    for _ in range(3 * 80):
        if crowd.spawn_due:
            spawn_steps.append(crowd.steps)
            assert crowd.spawn(ROBOT, GOAL) == 12
            assert not crowd.spawn_due
        crowd.step()
    assert spawn_steps == [0, 80, 160]
    assert sum(crowd.placed.values()) == 36 and sum(crowd.skipped.values()) == 0
    assert all(count == 12 for count in crowd.placed.values())


def test_agents_leave_at_the_end_of_their_lifetime(open_map: StaticObstacles) -> None:
    crowd = make_crowd(open_map, lifetime_steps=10)
    crowd.spawn(ROBOT, GOAL)
    for _ in range(9):
        crowd.step()
    assert len(crowd) == 12 and (crowd.ages == 9).all()  # 40 m to go: nobody arrives in 2.25 s
    crowd.step()
    assert len(crowd) == 0


def test_agents_leave_when_they_reach_their_goal(open_map: StaticObstacles) -> None:
    crowd = make_crowd(open_map, spawn_square_m=4.0, spawn_robot_gap_m=0.1, lifetime_steps=1000)
    crowd.spawn(ROBOT, GOAL)
    assert len(crowd) > 0
    last_seen: dict[int, float] = {}
    while len(crowd) and crowd.steps < 200:
        crowd.step()
        gaps = np.linalg.norm(crowd.goals - crowd.positions, axis=1) - crowd.radii
        assert (gaps > 0).all()  # an agent within its radius of its goal has left
        last_seen.update(zip(crowd.ids.tolist(), gaps.tolist(), strict=True))
    assert len(crowd) == 0 and crowd.steps < 200
    top_step_m = max(CrowdConfig().bicycle_speed_m_s) * CrowdConfig().dt_s
    assert max(last_seen.values()) <= top_step_m  # each left on the step it arrived


def test_same_seed_same_trajectories_other_seed_other_ones(kluuvi: Dataset) -> None:
    episode = kluuvi.episode(kluuvi.episode_ids()[-1])
    obstacles, robot, goal = scene(episode)
    first, again, other = (run(make_crowd(obstacles, seed), robot[:200], goal) for seed in (7, 7, 8))
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    assert not all(a.shape == b.shape and np.array_equal(a, b) for a, b in zip(first, other, strict=True))


def test_robot_is_invisible_to_agents(open_map: StaticObstacles) -> None:
    assert list(inspect.signature(Crowd.step).parameters) == ["self"]  # nothing about the robot goes in
    anchor = np.repeat(ROBOT[None], 160, axis=0)  # both runs spawn around the same robot position
    alone = run(make_crowd(open_map, seed=3), anchor, GOAL)
    # Beside it, a 0.3 m robot at 3 m/s chases the nearest agent, running into it if it can.
    beside = make_crowd(open_map, seed=3)
    robot, contacts = ROBOT.copy(), 0
    for step, position in enumerate(anchor):
        if beside.spawn_due:
            beside.spawn(position, GOAL)
        beside.step()
        if len(beside):
            offsets = beside.positions - robot
            distances = np.linalg.norm(offsets, axis=1)
            nearest = int(np.argmin(distances))
            robot = robot + offsets[nearest] * min(1.0, 0.75 / max(distances[nearest], 1e-9))
            contacts += int(np.any(np.linalg.norm(beside.positions - robot, axis=1) < 0.3 + beside.radii))
        assert np.array_equal(beside.positions, alone[step])
    assert contacts > 10  # the robot ran into agents many times, and they never reacted


def test_views_are_read_only(open_map: StaticObstacles) -> None:
    crowd = make_crowd(open_map)
    crowd.spawn(ROBOT, GOAL)
    crowd.step()
    for view in (crowd.positions, crowd.velocities, crowd.radii, crowd.types, crowd.ages):
        with pytest.raises(ValueError):
            view[...] = 0


def test_spawning_in_a_fully_occupied_square_skips_and_counts_every_agent() -> None:
    solid = StaticObstacles.from_grid(np.ones((OPEN_SIZE, OPEN_SIZE), dtype=bool), OPEN_RES)
    crowd = make_crowd(solid, spawn_tries=1000)
    began = time.perf_counter()
    assert crowd.spawn(ROBOT, GOAL) == 0
    assert time.perf_counter() - began < 1.0
    assert crowd.skipped == dict.fromkeys(AGENT_TYPES, 4) and len(crowd) == 0
    crowd.step()  # an empty crowd steps too


def test_spawn_squares_off_the_map_place_nobody(open_map: StaticObstacles) -> None:
    crowd = make_crowd(open_map)
    assert crowd.spawn(np.array([1.0, 1.0]), np.array([-50.0, -50.0])) == 0
    assert sum(crowd.skipped.values()) == 12


@pytest.mark.parametrize(
    "bad",
    [{"adult_speed_m_s": (1.0, 0.5)}, {"child_radius_m": (0.2,)}, {"dt_s": 0.0}, {"routing": "astar"}],
)
def test_bad_settings_are_refused(bad: dict) -> None:
    with pytest.raises(InvalidSetting, match=next(iter(bad))) as refused:
        CrowdConfig(**bad)
    assert refused.value.key == next(iter(bad))


def scene(episode: EpisodeRecord) -> tuple[StaticObstacles, np.ndarray, np.ndarray]:
    """An episode's obstacles, and a robot driving its A* path at ~3 m/s (0.75 m a step), then waiting."""
    grid, res = episode.map.occupied, episode.map.resolution_m
    path = cell_centres(episode.path, grid.shape[0], res)
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    at = np.minimum(np.arange(400) * 0.75, along[-1])
    robot = np.column_stack([np.interp(at, along, path[:, 0]), np.interp(at, along, path[:, 1])])
    return StaticObstacles.from_grid(grid, res), robot, path[-1]


def test_agents_never_enter_a_building(kluuvi: Dataset) -> None:
    placed = 0
    for episode_id in kluuvi.episode_ids():
        episode = kluuvi.episode(episode_id)
        obstacles, robot, goal = scene(episode)
        crowd = make_crowd(obstacles, seed=len(episode_id))
        for positions in run(crowd, robot, goal):
            assert not occupied_at(episode.map.occupied, episode.map.resolution_m, positions).any()
        placed += sum(crowd.placed.values())
    assert placed >= 100


def test_obstacle_polygons_cover_every_occupied_cell(kluuvi: Dataset) -> None:
    for map_id in sorted({kluuvi.episode(e).map.map_id for e in kluuvi.episode_ids()}):
        grid, res = kluuvi.map(map_id).occupied, kluuvi.map(map_id).resolution_m
        polygons = trace_obstacles(grid, res)
        union = shapely.union_all(polygons)
        free = np.argwhere(~grid)
        assert shapely.contains_xy(union, *cell_centres(np.argwhere(grid), grid.shape[0], res).T).all()
        # Simplified, not bloated: most free cells stay free.
        assert shapely.contains_xy(union, *cell_centres(free, grid.shape[0], res).T).mean() < 0.1


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    fill=st.floats(0.05, 0.6),
    resolution_m=st.sampled_from([0.1, 0.25, 1.0]),
)
def test_traced_polygons_cover_random_grids_and_room_is_the_distance_to_them(
    seed: int, fill: float, resolution_m: float
) -> None:
    rng = np.random.default_rng(seed)
    grid = rng.random((24, 24)) < fill
    polygons = trace_obstacles(grid, resolution_m)
    union = shapely.union_all(polygons)
    occupied = cell_centres(np.argwhere(grid), 24, resolution_m)
    assert shapely.contains_xy(union, *occupied.T).all()
    # RVO2: obstacles counter-clockwise, holes (an obstacle seen from inside) clockwise, rings unclosed.
    assert all(p.exterior.is_ccw and not any(h.is_ccw for h in p.interiors) for p in polygons)
    rings = rvo_rings(polygons)
    assert len(rings) == sum(1 + len(p.interiors) for p in polygons)
    assert all(len(ring) >= 3 and not np.array_equal(ring[0], ring[-1]) for ring in rings)
    points = rng.uniform(-resolution_m, 25 * resolution_m, size=(200, 2))
    room = StaticObstacles.from_grid(grid, resolution_m).room_m(points)
    on_map = np.all((points >= 0) & (points <= 24 * resolution_m), axis=1)
    # Room is the distance to the buildings and to the walls around the map, whichever is nearer.
    walled = shapely.union_all([*polygons, *map_edge_walls((24 * resolution_m, 24 * resolution_m))])
    assert np.allclose(room[on_map], shapely.distance(walled, shapely.points(points[on_map])))
    assert (room[~on_map] == -np.inf).all()  # nothing is known off the map: never room to place an agent


def test_moving_the_obstacle_window_keeps_every_agent_as_it_was(open_map: StaticObstacles) -> None:
    """A spawn far away rebuilds the simulator around the crowd; a window covering everything never does."""
    moving, fixed = make_crowd(open_map, seed=5), make_crowd(open_map, seed=5, obstacle_margin_m=1e4)
    for robot in (ROBOT, ROBOT - np.array([60.0, 0.0])):
        for crowd in (moving, fixed):
            crowd.spawn(robot, GOAL)
        for _ in range(40):
            moving.step()
            fixed.step()
            assert np.array_equal(moving.positions, fixed.positions)
            assert np.array_equal(moving.velocities, fixed.velocities)
    assert sum(moving.placed.values()) == 24


def test_clipping_keeps_exactly_the_obstacles_inside_the_box(kluuvi: Dataset) -> None:
    occupied = kluuvi.map("kluuvi/r0001c0001").occupied
    obstacles = StaticObstacles.from_grid(occupied, kluuvi.map("kluuvi/r0001c0001").resolution_m)
    box = (12.0, 7.5, 41.0, 33.0)
    clipped = obstacles.clip(box)
    expected = shapely.intersection(shapely.union_all(obstacles.polygons), shapely.box(*box))
    assert len(clipped.polygons) > 0 and all(p.exterior.is_ccw for p in clipped.polygons)
    assert shapely.union_all(clipped.polygons).symmetric_difference(expected).area < 1e-9


def test_the_map_is_walled_so_orca_keeps_agents_on_it(open_map: StaticObstacles) -> None:
    """ORCA sees walls just outside every edge (an agent pushed off the map would walk through whatever the
    next map holds), and they block nothing on the map."""
    width, height = open_map.size_m
    union = shapely.union_all(open_map.polygons)
    outside = np.array(
        [
            [-0.5, height / 2],
            [width + 0.5, height / 2],
            [width / 2, -0.5],
            [width / 2, height + 0.5],
            [-0.5, -0.5],
            [width + 0.5, height + 0.5],
        ]
    )
    assert shapely.contains_xy(union, *outside.T).all()
    inside = np.array([[0.01, height / 2], [width - 0.01, 0.01], [width / 2, height / 2]])
    assert not shapely.contains_xy(union, *inside.T).any()


# -- routing around buildings and spawns that fill up -------------------------------------------------------

WALL_X, WALL_END_Y = 120.0, 115.0
"""A 2 m wall across the spawn square ahead of ROBOT (toward GOAL_EAST), from y = 40 m to its end at 115 m;
the square spans x 100-140 m, y 80-120 m, so the short way past the wall is round its north end."""
GOAL_EAST = np.array([160.0, 100.0])


def open_grid() -> np.ndarray:
    return np.zeros((OPEN_SIZE, OPEN_SIZE), dtype=bool)


def block(grid: np.ndarray, x_m: tuple[float, float], y_m: tuple[float, float]) -> np.ndarray:
    """Occupy the cells of ``grid`` (OPEN_RES cells, row 0 north) inside a map-frame box."""
    rows = slice(OPEN_SIZE - round(y_m[1] / OPEN_RES), OPEN_SIZE - round(y_m[0] / OPEN_RES))
    grid[rows, round(x_m[0] / OPEN_RES) : round(x_m[1] / OPEN_RES)] = True
    return grid


@pytest.fixture(scope="module")
def walled() -> StaticObstacles:
    return StaticObstacles.from_grid(
        block(open_grid(), (WALL_X - 1, WALL_X + 1), (40.0, WALL_END_Y)), OPEN_RES
    )


def route_length(start: np.ndarray, waypoints: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(np.vstack([start, waypoints]), axis=0), axis=1).sum())


def test_a_route_goes_round_the_end_of_a_wall(walled: StaticObstacles) -> None:
    """From 10 m west of the wall to 10 m east of it, 15 m south of its end: round the end is at least
    2·√(9² + 15²) + 2 = 37.0 m (touching the raw wall's corners); with the corners grown by the traced
    polygon's 0.55 m, the radius 0.3 m and half a routing cell, 2·√(7.65² + 16.35²) + 4.7 = 40.8 m, and the
    planned turns may add a little; straight through would be 20 m."""
    start, goal = np.array([WALL_X - 10, 100.0]), np.array([WALL_X + 10, 100.0])
    waypoints = walled.routing.route(start, goal, 0.3)
    assert waypoints is not None and np.array_equal(waypoints[-1], goal)
    assert 37.0 <= route_length(start, waypoints) <= 41.5
    assert waypoints[:, 1].max() > WALL_END_Y  # round the end, not through the wall
    corners = np.vstack([start, waypoints])
    legs = shapely.linestrings(np.stack([corners[:-1], corners[1:]], axis=1))
    assert (shapely.distance(shapely.union_all(walled.polygons), legs) > 0).all()


def test_routed_waypoints_keep_clear_of_every_building(kluuvi: Dataset) -> None:
    """Random reachable pairs on the real maps: every turn keeps the agent's radius from the polygons ORCA
    sees, and no leg of the route (from the start on) comes within half of it."""
    rng = np.random.default_rng(0)
    routes = 0
    for map_id in sorted({kluuvi.episode(e).map.map_id for e in kluuvi.episode_ids()}):
        record = kluuvi.map(map_id)
        obstacles = StaticObstacles.from_grid(record.occupied, record.resolution_m)
        union = shapely.union_all(obstacles.polygons)
        points = rng.uniform(0, obstacles.size_m[0], size=(2, 400, 2))
        radii = rng.uniform(0.15, 0.7, size=400)
        room = obstacles.room_m(points.reshape(-1, 2)).reshape(2, -1)
        usable = (room[0] >= radii + 0.3) & (room[1] >= radii)
        reachable = obstacles.routing.reachable(points[0], points[1], radii)
        for start, goal, radius in zip(
            points[0][usable & reachable],
            points[1][usable & reachable],
            radii[usable & reachable],
            strict=True,
        ):
            waypoints = obstacles.routing.route(start, goal, radius)
            assert waypoints is not None  # reachable means routable
            turns = shapely.points(waypoints[:-1])
            assert (shapely.distance(union, turns) >= radius).all()
            corners = np.vstack([start, waypoints])
            legs = shapely.linestrings(np.stack([corners[:-1], corners[1:]], axis=1))
            assert (shapely.distance(union, legs) >= radius / 2).all()
            routes += 1
    assert routes >= 100


def stalls_and_arrivals(crowd: Crowd, steps: int) -> tuple[set[int], set[int]]:
    """Step the crowd: the ids that stood still (under 0.1 m/s) for 5 s in a row, and those that arrived."""
    still: dict[int, int] = {}
    stalled, arrived = set(), set()
    for _ in range(steps):
        before = dict(zip(crowd.ids.tolist(), crowd.ages.tolist(), strict=True))
        crowd.step()
        left = set(before) - set(crowd.ids.tolist())
        arrived |= {i for i in left if before[i] + 1 < crowd.config.lifetime_steps}
        for agent, speed in zip(
            crowd.ids.tolist(), np.linalg.norm(crowd.velocities, axis=1).tolist(), strict=True
        ):
            still[agent] = still.get(agent, 0) + 1 if speed < 0.1 else 0
            if still[agent] >= 20:
                stalled.add(agent)
    return stalled, arrived


def test_a_walled_off_agent_goes_round_with_routing_path_and_stalls_with_straight(
    walled: StaticObstacles,
) -> None:
    """One agent at a time (no crowd to jostle it). It is walled off when its start and goal lie on opposite
    sides of the wall, both more than 10 m south of its end: aimed straight, ORCA slides it along the wall
    to its goal's latitude and holds it there for good; routed, it goes round the end and arrives. Same
    seed, same spawn: the map is one street network, so routing "path" refuses nothing "straight" takes."""
    walled_off = 0
    for seed in range(30):
        outcomes = {}
        for routing in ROUTINGS:
            crowd = make_crowd(
                walled,
                seed,
                routing=routing,
                bicycles_per_spawn=0,
                children_per_spawn=0,
                adults_per_spawn=1,
                lifetime_steps=1200,
                spawn_period_steps=5000,
            )
            assert crowd.spawn(ROBOT, GOAL_EAST) == 1
            start, goal = crowd.positions[0], crowd.goals[0]
            outcomes[routing] = (start.tolist(), goal.tolist(), *stalls_and_arrivals(crowd, 800))
        assert outcomes["path"][:2] == outcomes["straight"][:2]
        start, goal = outcomes["path"][:2]
        if (start[0] - WALL_X) * (goal[0] - WALL_X) < 0 and max(start[1], goal[1]) < WALL_END_Y - 10:
            walled_off += 1
            assert outcomes["straight"][2:] == ({0}, set())  # stalled, never arrived
            assert outcomes["path"][2:] == (set(), {0})  # never stalled, arrived
    assert walled_off >= 4


def test_agents_are_sent_only_to_goals_they_can_reach() -> None:
    """A wall right across the map: routed agents start and end on the same side of it; aimed straight, some
    are sent through it."""
    split = StaticObstacles.from_grid(block(open_grid(), (WALL_X - 1, WALL_X + 1), (0.0, 200.0)), OPEN_RES)
    crossing = {}
    for routing in ROUTINGS:
        crowd = make_crowd(split, 4, routing=routing)
        assert crowd.spawn(ROBOT, GOAL_EAST) == 12
        crossing[routing] = int(((crowd.positions[:, 0] - WALL_X) * (crowd.goals[:, 0] - WALL_X) < 0).sum())
    assert crossing["path"] == 0 and crossing["straight"] > 0


def test_a_square_with_little_room_on_its_edges_still_fills_up() -> None:
    """Buildings everywhere but a street 8 m wide across the square's side edges (x 116-124 m; 6.9 m once
    the traced buildings grow 0.55 m): with a 0.4 m radius a candidate has its start (radius + 0.3 m from the
    buildings) and its goal (radius) in the street with probability ½ · (5.5/40) · (6.1/40) ≈ 1 %. 64 tries
    place an agent about half the time, so six agents nearly never; 1024 tries, all but certainly."""
    street = StaticObstacles.from_grid(~block(open_grid(), (116.0, 124.0), (0.0, 200.0)), OPEN_RES)
    counts, batch = [], []
    for seed in range(5):
        settings = {"adults_per_spawn": 2, "bicycles_per_spawn": 2, "children_per_spawn": 2}
        counts.append(make_crowd(street, seed, **settings).spawn(ROBOT, GOAL_EAST))
        batch.append(make_crowd(street, seed, spawn_tries=64, **settings).spawn(ROBOT, GOAL_EAST))
    assert counts == [6] * 5
    assert sum(batch) < 5 * 6


@pytest.mark.parametrize("routing", ROUTINGS)
def test_every_routing_is_reproducible(kluuvi: Dataset, routing: str) -> None:
    episode = kluuvi.episode(kluuvi.episode_ids()[0])
    obstacles, robot, goal = scene(episode)
    first, again = (run(make_crowd(obstacles, 3, routing=routing), robot[:240], goal) for _ in range(2))
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))


def test_routing_straight_heads_for_the_goal_and_path_for_its_first_turn(walled: StaticObstacles) -> None:
    for routing in ROUTINGS:
        crowd = make_crowd(walled, 0, routing=routing)
        crowd.spawn(ROBOT, GOAL_EAST)
        turns = np.array([len(crowd.route(i)) > 1 for i in range(len(crowd))])
        assert np.array_equal(crowd.targets[~turns], crowd.goals[~turns])
        assert turns.any() == (routing == "path")
