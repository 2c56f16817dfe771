"""The Gymnasium environment on a small real Helsinki dataset: the contract and spaces, determinism,
collisions with buildings, success along the A* path with its checkpoints paid, timeouts, the look-ahead
against step, the invisible robot and the obstacle sectors against brute force."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from hmp.errors import EnvError
from hmp.sim.config import SimConfig
from hmp.sim.crowd import Crowd, CrowdConfig
from hmp.sim.entities import EntityType
from hmp.sim.env import (
    CrowdNavEnv,
    ObservationConfig,
    SensingCells,
    boundary_cells,
    max_entities,
    sector_obstacles,
)
from hmp.sim.geometry import ObstacleField, goal_angle, step_gaps
from hmp.sim.reward import RewardConfig
from hmp.sim.robot import step_all
from pipeline.frozen.dataset import Dataset

NO_CROWD = SimConfig(crowd=CrowdConfig(adults_per_spawn=0, bicycles_per_spawn=0, children_per_spawn=0))
"""A frozen (empty) crowd: the robot alone with the buildings, so every reward term is the robot's."""
TOP_SPEED_STRAIGHT = 1 + 4 * 16
"""Action index: the fastest speed, no turn."""


@pytest.fixture(scope="module")
def dataset(kluuvi_dataset: Dataset) -> Dataset:
    return kluuvi_dataset


@pytest.fixture(scope="module")
def episode_id(dataset: Dataset) -> str:
    return dataset.episode_ids("train")[0]


def started(dataset: Dataset, episode_id: str, config: SimConfig | None = None, seed: int = 7) -> CrowdNavEnv:
    env = CrowdNavEnv(dataset, config or SimConfig(), split="train")
    env.reset(seed=seed, options={"episode": episode_id})
    return env


def test_reset_and_step_follow_the_gymnasium_contract(dataset: Dataset, episode_id: str) -> None:
    env = CrowdNavEnv(dataset, split="train")
    check_env(env, skip_render_check=True)
    observation, info = env.reset(seed=3)
    assert observation in env.observation_space and info["episode"] in dataset.episode_ids("train")
    assert env.observation_space["robot"].shape == (14,)
    assert env.observation_space["entities"].shape == (max_entities(SimConfig(), ObservationConfig()), 11)
    assert env.max_entities == 12 + 16 and env.action_space.n == 81
    d_goal, v_pref, theta, radius, vx, vy = observation["robot"][:6]  # at rest, facing the first path point
    assert d_goal == pytest.approx(np.linalg.norm(env.goal - env.robot.position))
    assert (v_pref, radius, vx, vy) == (3.0, 0.3, 0.0, 0.0) and -math.pi <= theta < math.pi
    observation, reward, terminated, truncated, info = env.step(0)
    assert observation in env.observation_space
    assert isinstance(reward, float) and isinstance(terminated, bool) and isinstance(truncated, bool)
    assert set(info) >= {"outcome", "hit", "elapsed_s", "checkpoint_entered", "min_gaps_m"}
    assert info["elapsed_s"] == env.dt_s and set(info["min_gaps_m"]) == set("ABCO")
    rows = observation["entities"][observation["mask"] == 1]
    assert np.all(rows[:, 7:].sum(axis=1) == 1)  # one type each
    assert np.allclose(rows[:, 5], np.linalg.norm(rows[:, :2], axis=1))  # d is the centre distance


def test_the_same_seed_episode_and_actions_give_the_same_episode(dataset: Dataset, episode_id: str) -> None:
    actions = np.random.default_rng(0).integers(0, 81, size=30)
    runs = []
    for _ in range(2):
        env = started(dataset, episode_id, seed=11)
        runs.append([env.step(int(a))[:2] for a in actions])
    for (obs_a, reward_a), (obs_b, reward_b) in zip(*runs, strict=True):
        assert reward_a == reward_b
        assert all(np.array_equal(obs_a[key], obs_b[key]) for key in obs_a)
    env = CrowdNavEnv(dataset, split="train")
    assert env.reset(seed=5)[1]["episode"] == env.reset(seed=5)[1]["episode"]


def test_driving_straight_into_a_building_collides_with_type_o(dataset: Dataset, episode_id: str) -> None:
    env = started(dataset, episode_id, NO_CROWD)
    rows, cols = np.nonzero(env.episode.map.occupied)
    res, height = env.episode.map.resolution_m, env.episode.map.occupied.shape[0]
    cells = np.stack([(cols + 0.5) * res, (height - rows - 0.5) * res], axis=1)
    nearest = cells[np.argmin(np.linalg.norm(cells - env.robot.position, axis=1))]
    turn = (goal_angle(env.robot.position, nearest) - env.robot.heading_rad) % (2 * math.pi)
    action = TOP_SPEED_STRAIGHT + round(turn / (2 * math.pi / 16)) % 16
    for _ in range(40):
        _, reward, terminated, truncated, info = env.step(action)
        action = TOP_SPEED_STRAIGHT
        if terminated:
            break
    assert terminated and not truncated
    assert info["outcome"] == "collision" and info["hit"] == "O" and info["min_gaps_m"]["O"] < 0
    assert reward < 0


def test_following_the_a_star_path_reaches_the_goal_and_pays_every_checkpoint(
    dataset: Dataset, episode_id: str
) -> None:
    env = started(dataset, episode_id, NO_CROWD)
    res, height = env.episode.map.resolution_m, env.episode.map.occupied.shape[0]
    path = np.stack([(env.episode.path[:, 1] + 0.5) * res, (height - env.episode.path[:, 0] - 0.5) * res], 1)
    rewards, paid = [], 0
    for _ in range(400):
        closest = int(np.argmin(np.linalg.norm(path - env.robot.position, axis=1)))
        target = path[min(closest + 10, len(path) - 1)]  # a point ~1 m ahead along the path
        candidates = step_all(env.robot, env.actions, env.dt_s).position
        _, reward, terminated, truncated, info = env.step(
            int(np.argmin(np.linalg.norm(candidates - target, axis=1)))
        )
        rewards.append(reward)
        paid += info["checkpoint_entered"]
        if terminated or truncated:
            break
    assert info["outcome"] == "success" and terminated and not truncated
    assert len(env.checkpoints) >= 2 and paid == len(env.checkpoints)
    # R_time by Eq. R_time with t_pref = the A* path at 3 m/s and t_max = 180 s; no discomfort (p_disc(O) = 0)
    t, t_pref = info["elapsed_s"], env.episode.path_length_m / 3.0
    time_reward = 1.0 if t < t_pref else (180.0 - t) / (180.0 - t_pref)
    assert sum(rewards) == pytest.approx(0.3 * len(env.checkpoints) + 3.0 + time_reward)


def test_running_out_of_time_truncates_with_the_proximity_reward(dataset: Dataset, episode_id: str) -> None:
    config = dataclasses.replace(NO_CROWD, reward=RewardConfig(time_max_s=1.0))
    env = started(dataset, episode_id, config)
    outcomes = [env.step(0) for _ in range(4)]
    assert [o[3] for o in outcomes] == [False, False, False, True]
    assert not any(o[2] for o in outcomes) and outcomes[-1][4]["outcome"] == "timeout"
    d_goal = np.linalg.norm(env.robot.position - env.goal)  # R_prox with d_max the start-goal distance
    assert outcomes[-1][1] == pytest.approx(1 - d_goal / env.episode.euclidean_m)


@pytest.mark.parametrize("crowd", [False, True])
def test_the_lookahead_matches_step(dataset: Dataset, episode_id: str, crowd: bool) -> None:
    """Against a twin env (same seed, episode and prefix of actions: a copy). With the crowd frozen the
    reward is the robot's alone (obstacles, goal, checkpoints) and must match exactly; with a live ORCA
    crowd only the robot's state is exact, since the look-ahead moves agents at constant velocity."""
    config = SimConfig() if crowd else NO_CROWD
    prefix = [TOP_SPEED_STRAIGHT - 16] * 3  # a few steps in, so the state is not the start's

    def twin() -> CrowdNavEnv:
        env = started(dataset, episode_id, config)
        for action in prefix:
            env.step(action)
        return env

    robot_states, entity_states, rewards, done, collision, _ = twin().lookahead()
    assert robot_states.shape == (81, 14) and rewards.shape == done.shape == (81,)
    for action in (0, 1, 17, 40, TOP_SPEED_STRAIGHT, 80):
        copy = twin()
        assert entity_states.shape == (81, int(copy._observe()["mask"].sum()), 11)
        observation, reward, terminated, truncated, info = copy.step(action)
        np.testing.assert_allclose(robot_states[action], observation["robot"], rtol=0, atol=1e-12)
        if not crowd:
            assert rewards[action] == pytest.approx(reward, abs=1e-12)
            assert done[action] == (terminated or truncated)
            assert collision[action] == (info["outcome"] == "collision")


def test_the_robot_is_invisible_to_agents(dataset: Dataset, episode_id: str) -> None:
    still, moving = started(dataset, episode_id), started(dataset, episode_id)
    actions = np.random.default_rng(1).integers(0, 81, size=50)
    seen = 0
    for action in actions:
        still.step(0)
        moving.step(int(action))
        assert np.array_equal(still.crowd.ids, moving.crowd.ids)
        assert np.array_equal(still.crowd.positions, moving.crowd.positions)
        seen += len(still.crowd)
    assert seen > 0


def toward_nearest_agent(env: CrowdNavEnv) -> int:
    """The action whose next position is nearest the nearest agent (0, standing, without agents)."""
    if not len(env.crowd):
        return 0
    nearest = env.crowd.positions[np.argmin(np.linalg.norm(env.crowd.positions - env.robot.position, axis=1))]
    ends = step_all(env.robot, env.actions, env.dt_s).position
    return int(np.argmin(np.linalg.norm(ends - nearest, axis=1)))


def test_the_robot_is_invisible_to_agents_it_drives_into(dataset: Dataset, episode_id: str) -> None:
    """Driven at the nearest agent until it hits one, the robot leaves the crowd's every position as beside
    a robot standing still, and the crowd's simulator holds the crowd's agents and nobody else."""
    still, moving = started(dataset, episode_id), started(dataset, episode_id)
    closest, ended = np.inf, False
    while not ended and moving.steps < 400:
        still.step(0)
        _, _, terminated, truncated, _ = moving.step(toward_nearest_agent(moving))
        ended = terminated or truncated
        assert np.array_equal(still.crowd.ids, moving.crowd.ids)
        assert np.array_equal(still.crowd.positions, moving.crowd.positions)
        crowd = moving.crowd
        orca = crowd._orca  # no RVO2 agent for the robot
        assert orca.sim.get_num_agents() == len(crowd) + len(orca.free_slots)
        if len(crowd):
            gaps = np.linalg.norm(crowd.positions - moving.robot.position, axis=1) - crowd.radii
            closest = min(closest, float(gaps.min()))
    assert closest < 0.5  # it came near enough that a visible robot would have been avoided


def test_spawned_agents_start_clear_of_the_robot_by_their_radius_and_the_gap(
    dataset: Dataset, episode_id: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """At every spawn of an episode driven at the agents (small squares, frequent spawns: near the robot),
    each new agent starts at least its radius + ``spawn_robot_gap_m`` from the robot's centre."""
    crowd = dataclasses.replace(SimConfig().crowd, spawn_period_steps=5, spawn_square_m=8.0)
    env = started(dataset, episode_id, dataclasses.replace(SimConfig(), crowd=crowd))
    spawn, starts = Crowd.spawn, []

    def checked(self: Crowd, robot_position: np.ndarray, robot_goal: np.ndarray) -> int:
        count = spawn(self, robot_position, robot_goal)
        if count:
            gaps = np.linalg.norm(self.positions[-count:] - robot_position, axis=1) - self.radii[-count:]
            starts.append(float(gaps.min()))
        return count

    monkeypatch.setattr(Crowd, "spawn", checked)
    for _ in range(150):
        _, _, terminated, truncated, _ = env.step(toward_nearest_agent(env))
        if terminated or truncated:
            env.reset(seed=env.steps, options={"episode": episode_id})
    assert len(starts) > 10 and min(starts) >= crowd.spawn_robot_gap_m - 1e-9
    assert min(starts) < crowd.spawn_robot_gap_m + 1.0  # the squares were tight enough to test the gap


def test_obstacle_sectors_hold_the_nearest_boundary_cell_of_each_sector(
    dataset: Dataset, episode_id: str
) -> None:
    env = started(dataset, episode_id, NO_CROWD)
    occupied, res = env.episode.map.occupied, env.episode.map.resolution_m
    config = ObservationConfig(sectors=12, sensing_range_m=6.0)
    cells = SensingCells.of(boundary_cells(occupied, res), strip_m=4.0)  # strips finer than the range
    height, width = occupied.shape
    rng = np.random.default_rng(2)
    for _ in range(3):
        position = np.array([rng.uniform(15, 45), rng.uniform(15, 45)])
        angle = rng.uniform(-math.pi, math.pi)
        found = sector_obstacles(cells, position, angle, config)
        best: dict[int, float] = {}
        reach = math.ceil(config.sensing_range_m / res) + 1
        col0, row0 = int(position[0] / res), int(height - position[1] / res)
        for row in range(max(row0 - reach, 0), min(row0 + reach, height)):
            for col in range(max(col0 - reach, 0), min(col0 + reach, width)):
                neighbours = [(row - 1, col), (row + 1, col), (row, col - 1), (row, col + 1)]
                borders = any(
                    0 <= r < height and 0 <= c < width and not occupied[r, c] for r, c in neighbours
                )
                if not (occupied[row, col] and borders):
                    continue
                dx, dy = (col + 0.5) * res - position[0], (height - row - 0.5) * res - position[1]
                distance = math.hypot(dx, dy)
                if distance > config.sensing_range_m:
                    continue
                bearing = (math.atan2(dy, dx) - angle) % (2 * math.pi)
                sector = min(int(bearing // (2 * math.pi / config.sectors)), config.sectors - 1)
                best[sector] = min(best.get(sector, math.inf), distance)
        distances = sorted(np.linalg.norm(found - position, axis=1))
        assert len(found) == len(best)
        np.testing.assert_allclose(distances, sorted(best.values()), atol=1e-9)


def test_step_gaps_are_each_types_minimum_of_the_numpy_definitions() -> None:
    rng = np.random.default_rng(3)
    occupied = np.zeros((60, 60), dtype=bool)
    occupied[20:30, 35:50] = True
    field = ObstacleField.from_grid(occupied, 0.1)
    start = np.array([2.5, 3.0])
    ends = start + rng.uniform(-0.8, 0.8, size=(81, 2))
    agents_start, agents_end = rng.uniform(1, 5, size=(7, 2)), rng.uniform(1, 5, size=(7, 2))
    radii = rng.uniform(0.2, 0.6, size=7)
    types = rng.integers(0, 2, size=7).astype(np.int8)  # no children: their column stays +inf
    found = step_gaps(field, start, ends, 0.3, agents_start, agents_end, radii, types)
    s = np.linspace(0, 1, 2001)[:, None, None, None]  # the closest approach, sampled finely
    apart = (agents_start + s * (agents_end - agents_start)) - (start + s * (ends[:, None, :] - start))
    agent_gaps = np.linalg.norm(apart, axis=-1).min(axis=0) - 0.3 - radii
    for kind in (0, 1):
        np.testing.assert_allclose(found[:, kind], agent_gaps[:, types == kind].min(axis=1), atol=2e-3)
        assert np.all(found[:, kind] <= agent_gaps[:, types == kind].min(axis=1) + 1e-12)
    assert np.all(found[:, 2] == np.inf)
    starts = np.broadcast_to(start, ends.shape)
    np.testing.assert_array_equal(found[:, 3], field.min_gap_along(starts, ends, 0.3))
    assert found[:, 3].min() < found[:, 3].max()  # the block is near enough to matter for some ends
    alone = step_gaps(field, start, ends[:1], 0.3, np.empty((0, 2)), np.empty((0, 2)), [], [])
    assert np.all(alone[0, :3] == np.inf) and alone[0, 3] == found[0, 3]


def test_running_into_an_agent_collides_with_its_type(dataset: Dataset, episode_id: str) -> None:
    env = started(dataset, episode_id)
    for _ in range(100):  # chase the nearest agent's constant-velocity prediction
        nearest = int(np.argmin(np.linalg.norm(env.crowd.positions - env.robot.position, axis=1)))
        target = env.crowd.positions[nearest] + env.crowd.velocities[nearest] * env.dt_s
        candidates = step_all(env.robot, env.actions, env.dt_s).position
        _, reward, terminated, _, info = env.step(int(np.argmin(np.linalg.norm(candidates - target, axis=1))))
        if terminated:
            break
    assert info["outcome"] == "collision" and info["hit"] in "ABC"
    hit = EntityType("ABC".index(info["hit"]))
    assert info["min_gaps_m"][info["hit"]] < 0
    penalty = env.config.reward.collision_penalties[hit]
    d_goal = np.linalg.norm(env.robot.position - env.goal)
    assert reward == pytest.approx(penalty + 1 - d_goal / env.episode.euclidean_m)


@pytest.mark.parametrize("action", [-1, 81, 1.9, "3", None, np.float64(2.0), np.array([3])])
def test_an_action_outside_the_81_is_refused(dataset: Dataset, episode_id: str, action: object) -> None:
    env = started(dataset, episode_id, NO_CROWD)
    with pytest.raises(EnvError, match=r"not an integer in 0\.\.80"):
        env.step(action)
    assert env.steps == 0  # nothing was simulated


def test_integer_actions_of_any_integer_type_run(dataset: Dataset, episode_id: str) -> None:
    env = started(dataset, episode_id, NO_CROWD)
    for action in (0, np.int64(80), np.int8(3), np.array(5)):
        env.step(action)
    assert env.steps == 4


def test_a_step_before_reset_is_refused(dataset: Dataset) -> None:
    with pytest.raises(EnvError, match="before reset"):
        CrowdNavEnv(dataset, NO_CROWD).step(0)


def test_an_agent_leaving_on_a_step_still_counts_in_its_gaps(dataset: Dataset, episode_id: str) -> None:
    """With a lifetime of one step every agent leaves on the first one; the robot's gaps over that step are
    still measured to them (not +inf), against both bodies moving linearly over [t − Δt, t]."""
    crowd = dataclasses.replace(SimConfig().crowd, lifetime_steps=1)
    env = started(dataset, episode_id, dataclasses.replace(SimConfig(), crowd=crowd))
    start = env.robot.position
    _, _, _, _, info = env.step(0)  # stand still
    assert len(env.crowd) == 0
    move = env.crowd.last_move
    assert move is not None and len(move.before) > 0
    s = np.linspace(0.0, 1.0, 2001)[:, None, None]
    centres = move.before + s * (move.after - move.before)  # (samples, agents, 2)
    sampled = np.linalg.norm(centres - start, axis=-1).min(axis=0) - 0.3 - move.radii
    for kind in (EntityType.ADULT, EntityType.BICYCLE, EntityType.CHILD):
        expected = sampled[move.types == kind].min()
        assert info["min_gaps_m"][kind.letter] == pytest.approx(expected, abs=1e-3)
