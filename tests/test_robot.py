"""The robot's action set and unicycle step (items 3 and 4 of the simulator issue)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hmp.sim.geometry import (
    ObstacleField,
    from_robot_frame,
    goal_angle,
    step_gaps,
    to_robot_frame,
    velocity_from_robot_frame,
    velocity_to_robot_frame,
)
from hmp.sim.robot import RobotConfig, RobotState, action_set, step, step_all

CONFIG = RobotConfig()
angles = st.floats(-10.0, 10.0, allow_nan=False)
coords = st.floats(-500.0, 500.0, allow_nan=False)


def test_there_are_81_actions_and_the_first_is_stop():
    actions = CONFIG.actions
    assert len(actions) == 81
    assert actions.speed_m_s[0] == 0.0 and actions.rotation_rad[0] == 0.0
    assert np.all(actions.speed_m_s[1:] > 0)


def test_speeds_are_exponentially_spaced_up_to_v_pref():
    speeds = np.unique(CONFIG.actions.speed_m_s[1:])
    expected = [(math.exp(i / 5) - 1) / (math.e - 1) * CONFIG.v_pref_m_s for i in range(1, 6)]
    np.testing.assert_allclose(speeds, expected)
    assert speeds[-1] == pytest.approx(CONFIG.v_pref_m_s)


def test_each_speed_has_16_uniform_headings_in_0_to_2pi():
    actions = CONFIG.actions
    for speed in np.unique(actions.speed_m_s[1:]):
        rotations = np.sort(actions.rotation_rad[actions.speed_m_s == speed])
        np.testing.assert_allclose(rotations, np.arange(16) * 2 * np.pi / 16)


def test_action_set_follows_its_settings():
    actions = action_set(RobotConfig(speed_samples=2, rotation_samples=4))
    assert len(actions) == 1 + 2 * 4


@given(coords, coords, angles, st.integers(0, 80))
def test_headings_are_relative_to_the_current_heading(x, y, heading, action):
    state = RobotState(x, y, heading)
    nxt = step(state, CONFIG.actions, action, dt_s=0.25)
    speed = CONFIG.actions.speed_m_s[action]
    expected_heading = heading + CONFIG.actions.rotation_rad[action]
    np.testing.assert_allclose(
        nxt.velocity, speed * np.array([math.cos(expected_heading), math.sin(expected_heading)]), atol=1e-9
    )
    np.testing.assert_allclose(nxt.position, state.position + 0.25 * nxt.velocity, atol=1e-9)
    assert 0 <= nxt.heading_rad < 2 * math.pi


def test_stop_keeps_position_and_heading():
    state = RobotState(3.0, 4.0, 1.0, 2.0, 0.5)
    nxt = step(state, CONFIG.actions, 0, dt_s=0.25)
    assert (nxt.x_m, nxt.y_m, nxt.heading_rad) == (3.0, 4.0, 1.0)
    assert (nxt.vx_m_s, nxt.vy_m_s) == (0.0, 0.0)


def test_full_speed_straight_ahead_moves_v_pref_dt_along_the_heading():
    state = RobotState(0.0, 0.0, math.pi / 2)
    nxt = step(state, CONFIG.actions, 1 + 4 * 16, dt_s=0.25)  # fastest speed, rotation 0
    np.testing.assert_allclose(nxt.position, [0.0, 0.75], atol=1e-12)


@given(coords, coords, angles)
def test_step_all_agrees_with_one_step_per_action(x, y, heading):
    state = RobotState(x, y, heading)
    everything = step_all(state, CONFIG.actions, 0.25)
    assert everything.position.shape == (81, 2) and everything.heading_rad.shape == (81,)
    for action in (0, 1, 17, 80):
        one = step(state, CONFIG.actions, action, 0.25)
        np.testing.assert_allclose(everything.position[action], one.position)
        np.testing.assert_allclose(everything.velocity[action], one.velocity)


def test_settings_must_be_positive():
    with pytest.raises(ValueError, match="positive"):
        RobotConfig(v_pref_m_s=0.0)


# --- geometry: robot-centric frame, closest approach, obstacle clearance -------------------------------

points = st.tuples(coords, coords).map(np.array)


@given(points, points, points.filter(lambda g: np.linalg.norm(g) > 1e-3))
def test_robot_frame_round_trips(point, origin, goal_offset):
    angle = goal_angle(origin, origin + goal_offset)
    there = to_robot_frame(point, origin, angle)
    np.testing.assert_allclose(from_robot_frame(there, origin, angle), point, atol=1e-6)
    velocity = point / 100
    back = velocity_from_robot_frame(velocity_to_robot_frame(velocity, angle), angle)
    np.testing.assert_allclose(back, velocity, atol=1e-9)


@given(points, points.filter(lambda g: np.linalg.norm(g) > 1e-3))
def test_the_goal_lies_on_the_robot_frame_x_axis(origin, goal_offset):
    goal = origin + goal_offset
    there = to_robot_frame(goal, origin, goal_angle(origin, goal))
    np.testing.assert_allclose(there, [np.linalg.norm(goal_offset), 0.0], atol=1e-6)


def test_frame_rotation_is_vectorised_over_leading_axes():
    pts = np.random.default_rng(0).normal(size=(81, 12, 2))
    angles = np.linspace(0, 6, 81)[:, None]
    out = to_robot_frame(pts, np.zeros(2), angles)
    np.testing.assert_allclose(out[5, 3], to_robot_frame(pts[5, 3], np.zeros(2), angles[5, 0]))
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), np.linalg.norm(pts, axis=-1))


small = st.floats(-5.0, 5.0, allow_nan=False)
small_points = st.tuples(small, small).map(np.array)


NO_WALLS = ObstacleField.from_grid(np.zeros((4, 4), bool), 1.0)


def agent_gaps(a0, a1, a_radius, b0, b1, b_radius) -> np.ndarray:
    """``(A, n)`` robot–agent gaps over a step through :func:`step_gaps`, one agent type at a time."""
    a1, b0, b1 = np.atleast_2d(a1), np.atleast_2d(b0), np.atleast_2d(b1)
    b_radius = np.broadcast_to(b_radius, len(b0))
    return np.stack(
        [step_gaps(NO_WALLS, a0, a1, a_radius, b0[i : i + 1], b1[i : i + 1], b_radius[i : i + 1], [0])[:, 0]
         for i in range(len(b0))], axis=-1,
    )  # fmt: skip


@settings(deadline=None)  # the first example loads the compiled kernel
@given(small_points, small_points, small_points, small_points)
def test_closest_gap_matches_a_fine_sampled_minimum(a0, a1, b0, b1):
    s = np.linspace(0, 1, 20001)[:, None]
    brute = np.min(np.linalg.norm((b0 + s * (b1 - b0)) - (a0 + s * (a1 - a0)), axis=-1)) - 0.3 - 0.2
    gap = agent_gaps(a0, a1, 0.3, b0, b1, 0.2)[0, 0]
    assert gap == pytest.approx(brute, abs=1e-3)
    assert gap <= brute + 1e-12


def test_closest_gap_takes_each_type_s_minimum_over_actions_and_agents():
    rng = np.random.default_rng(1)
    robot_end = rng.normal(size=(81, 2))
    agents_start, agents_end = rng.normal(size=(12, 2)), rng.normal(size=(12, 2))
    radii, types = rng.uniform(0.1, 0.5, size=12), np.repeat([0, 1, 2], 4)
    gaps = step_gaps(NO_WALLS, np.zeros(2), robot_end, 0.3, agents_start, agents_end, radii, types)
    each = agent_gaps(np.zeros(2), robot_end, 0.3, agents_start, agents_end, radii)
    assert gaps.shape == (81, 4)
    for kind in range(3):
        np.testing.assert_array_equal(gaps[:, kind], each[:, types == kind].min(axis=1))


def test_discs_passing_through_each_other_between_samples_collide():
    # Head-on at 3 m/s each: 1.5 m apart at both ends of the step, overlapping half-way.
    gap = agent_gaps(np.array([0.0, 0.0]), np.array([1.5, 0.0]), 0.3, np.array([1.5, 0]), np.zeros(2), 0.3)
    assert gap[0, 0] == pytest.approx(-0.6)


def _brute_clearance(occupied, res, pts):
    rows, cols = np.nonzero(occupied)
    centres = np.stack([(cols + 0.5) * res, (occupied.shape[0] - rows - 0.5) * res], axis=-1)
    return np.min(np.linalg.norm(pts[..., None, :] - centres, axis=-1), axis=-1) - res / 2


grids = st.integers(0, 2**32 - 1).map(lambda seed: np.random.default_rng(seed).random((9, 13)) < 0.15)


@given(grids)
def test_clearance_is_exact_at_cell_centres(occupied):
    occupied[4, 6] = True  # at least one obstacle
    res = 0.1
    field = ObstacleField.from_grid(occupied, res)
    rows, cols = np.indices(occupied.shape)
    centres = np.stack([(cols + 0.5) * res, (occupied.shape[0] - rows - 0.5) * res], axis=-1)
    np.testing.assert_allclose(field.clearance(centres), _brute_clearance(occupied, res, centres), atol=1e-5)


@given(grids, st.integers(0, 2**32 - 1))
def test_clearance_never_overestimates_between_centres(occupied, seed):
    occupied[4, 6] = True
    res = 0.1
    field = ObstacleField.from_grid(occupied, res)
    pts = np.random.default_rng(seed).uniform([0, 0], [13 * res, 9 * res], size=(200, 2))
    brute = _brute_clearance(occupied, res, pts)
    got = field.clearance(pts)
    assert np.all(got <= brute + 1e-5)
    assert np.all(got >= brute - math.sqrt(2) * res - 1e-5)


def test_off_the_map_is_an_obstacle_and_an_empty_map_has_none():
    field = ObstacleField.from_grid(np.zeros((5, 5), bool), 0.1)
    assert np.isinf(field.clearance(np.array([0.25, 0.25])))
    assert field.clearance(np.array([-1.0, 0.25])) < 0


def test_min_gap_along_a_step_sees_a_wall_crossed_mid_step():
    occupied = np.zeros((10, 40), bool)
    occupied[:, 20] = True  # a one-cell wall at x = 2.0–2.1 m
    field = ObstacleField.from_grid(occupied, 0.1)
    start, end = np.array([[1.5, 0.5]]), np.array([[2.6, 0.5]])
    assert field.clearance(start)[0] > 0.3 and field.clearance(end)[0] > 0.3
    assert field.min_gap_along(start, end, 0.3)[0] < 0
    far = field.min_gap_along(np.array([0.55, 0.55]), np.array([1.05, 0.55]), 0.3)
    exact = 2.05 - 1.05 - 0.05 - 0.3  # at the end, nearest the wall
    assert exact - math.sqrt(2) * 0.1 <= far <= exact + 1e-6


def test_a_segment_s_wall_gap_does_not_depend_on_the_batch() -> None:
    """A step and the 81-action look-ahead must agree on walls: a segment gets the same samples alone or
    beside a longer one (they once differed by millimetres and turned near misses into collisions)."""
    occupied = np.zeros((60, 60), bool)
    occupied[20:40, 31:40] = True
    field = ObstacleField.from_grid(occupied, 0.1)
    start, end = np.array([[1.0, 1.5]]), np.array([[2.83, 2.61]])
    alone = field.min_gap_along(start, end, 0.3)
    batched = field.min_gap_along(np.vstack([start, [[0.2, 0.2]]]), np.vstack([end, [[5.7, 5.1]]]), 0.3)
    assert alone[0] == batched[0]
