"""Checkpoints on the global path: every 15 m of arc length, radius 5 m, paid once when p_t is inside, K = 2
selected sequentially or nearest-first, as the paper states them."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hmp.sim.checkpoints import (
    CheckpointConfig,
    Checkpoints,
    features,
    for_episode,
    for_path,
    path_to_metres,
    place_along,
    select,
    targets,
    visit,
)
from hmp.sim.geometry import ObstacleField
from pipeline.frozen.dataset import EpisodeRecord, MapRecord

CONFIG = CheckpointConfig()
GOAL_RADIUS = 0.3


def table_features(cps: Checkpoints, selected: np.ndarray, position: np.ndarray) -> np.ndarray:
    """The features of the selected table entries themselves (the paper's aim)."""
    centres, radii = cps.table
    return features(cps.goal, centres[selected], radii[selected], position)


def l_path(res: float = 0.1) -> np.ndarray:
    """An A*-like cell path on a 600-row grid: 400 cells east, then 8-connected diagonally north-east."""
    east = [(500, c) for c in range(0, 400)]
    diagonal = [(500 - i, 400 + i) for i in range(1, 301)]
    return path_to_metres(np.array(east + diagonal), 600, res)


def test_cells_become_map_frame_centres():
    xy = path_to_metres(np.array([[0, 0], [9, 4]]), 10, 0.5)
    np.testing.assert_allclose(xy, [[0.25, 4.75], [2.25, 0.25]])


def test_checkpoints_lie_every_15_m_of_arc_length_before_the_goal():
    path = l_path()
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    total = arc[-1]  # 39.9 m east + 30 √2 ≈ 42.4 m diagonal
    cps = for_path(path, CONFIG, GOAL_RADIUS)
    assert len(cps) == math.floor(total / 15) == 5
    # Arc length of each centre, recovered by projecting on the polyline.
    for i, centre in enumerate(cps.centres, start=1):
        gaps = np.linalg.norm(path - centre, axis=1)
        j = int(np.argmin(gaps))
        assert arc[j] == pytest.approx(15 * i, abs=0.15)
        assert gaps[j] < 0.1
    np.testing.assert_allclose(cps.centres[0], path[0] + [15.0, 0.0])
    np.testing.assert_allclose(cps.goal, path[-1])


@given(st.floats(0.5, 200.0))
def test_a_straight_path_gets_a_checkpoint_at_each_multiple_of_d_short_of_the_goal(length):
    centres = place_along(np.array([[0.0, 0.0], [length, 0.0]]), 15.0)
    expected = [15.0 * i for i in range(1, 20) if 15.0 * i < length]
    np.testing.assert_allclose(centres[:, 0], expected)


def test_a_path_shorter_than_d_has_no_checkpoint_and_pads_with_the_goal():
    cps = for_path(np.array([[0.0, 0.0], [10.0, 0.0]]), CONFIG, GOAL_RADIUS)
    assert len(cps) == 0
    np.testing.assert_array_equal(select(cps, -1, np.zeros(2), CONFIG), [0, 0])
    f = table_features(cps, select(cps, -1, np.zeros(2), CONFIG), np.zeros(2))
    np.testing.assert_allclose(f, [[10.0, 10.0, 0.0, GOAL_RADIUS]] * 2)


def straight(n_checkpoints: int = 4):
    return for_path(np.array([[0.0, 0.0], [15.0 * n_checkpoints + 5, 0.0]]), CONFIG, GOAL_RADIUS)


def unvisited(cps) -> np.ndarray:
    return np.zeros(len(cps), dtype=bool)


def test_a_checkpoint_is_paid_once():
    cps = straight()  # cp 0 at x = 15, radius 5
    first = visit(cps, unvisited(cps), np.array([10.5, 0.0]))  # 4.5 m from its centre: inside
    assert first.entered and first.last == 0
    again = visit(cps, first.visited, np.array([12.0, 0.0]))  # still inside: no second payment
    assert not again.entered and again.last == 0


def test_inside_is_within_the_radius_inclusive():
    cps = straight()
    assert visit(cps, unvisited(cps), np.array([10.0, 0.0])).entered  # exactly 5 m from x = 15
    assert not visit(cps, unvisited(cps), np.array([9.99, 0.0])).entered


def test_only_the_end_of_the_step_counts():
    cps = straight()
    # A step from (10, 7.9) to (20, 1.9) passes 4.9 m from cp 0 (x = 15) mid-way, but p_t = (20, 1.9) is
    # √(5² + 1.9²) = 5.35 m from its centre: nothing is paid (the swept test paid it).
    assert not visit(cps, unvisited(cps), np.array([20.0, 1.9])).entered


def test_a_skipped_checkpoint_stays_payable_while_selection_moves_on():
    cps = for_path(np.array([[0.0, 0.0], [50.0, 0.0], [50.0, 3.0], [0.0, 3.0]]), CONFIG, GOAL_RADIUS)
    # A hairpin: cps 0-2 at x = 15, 30, 45 going east, 3-5 at x = 43, 28, 13 coming back (y = 3).
    np.testing.assert_allclose(cps.centres[:, 0], [15, 30, 45, 43, 28, 13])
    both = visit(cps, unvisited(cps), np.array([29.5, 2.0]))  # inside cps 1 and 4 at once: R_cp once
    assert both.entered and both.last == 4
    np.testing.assert_array_equal(both.visited, [False, True, False, False, True, False])
    np.testing.assert_array_equal(select(cps, both.last, np.array([29.5, 2.0]), CONFIG), [5, 6])
    later = visit(cps, both.visited, np.array([45.0, 0.0]))  # cp 2 was never visited: it pays
    assert later.entered and later.last == 4


def test_visits_are_vectorised_over_actions():
    cps = straight()  # cps at x = 15, 30, 45, 60
    ends = np.array([[9.0, 0.0], [10.0, 0.0], [25.0, 0.0], [40.0, 0.0]])
    seen = np.array([True, False, False, False])  # cp 0 visited already
    result = visit(cps, seen, ends)
    np.testing.assert_array_equal(result.entered, [False, False, True, True])
    np.testing.assert_array_equal(result.last, [0, 0, 1, 2])
    assert result.visited.shape == (4, 4)


def test_sequential_selection_takes_the_next_k_and_pads_with_the_goal():
    cps = straight(4)
    np.testing.assert_array_equal(select(cps, -1, np.zeros(2), CONFIG), [0, 1])
    np.testing.assert_array_equal(select(cps, 2, np.zeros(2), CONFIG), [3, 4])
    np.testing.assert_array_equal(select(cps, 3, np.zeros(2), CONFIG), [4, 4])  # 4 = the goal


def test_nearest_selection_starts_at_the_nearest_ahead_of_m_then_takes_the_next_ones():
    nearest = CheckpointConfig(selection="nearest")
    cps = straight(4)  # cps 0-3 at x = 15, 30, 45, 60; the goal (index 4) at 65
    # at x = 44 the nearest is cp 2 (1 m), then the consecutive cp 3: [2, 3], not the two nearest [2, 1]
    np.testing.assert_array_equal(select(cps, -1, np.array([44.0, 0.0]), nearest), [2, 3])
    np.testing.assert_array_equal(select(cps, 1, np.array([14.0, 0.0]), nearest), [2, 3])
    np.testing.assert_array_equal(select(cps, 2, np.array([62.0, 0.0]), nearest), [3, 4])  # goal pads
    np.testing.assert_array_equal(select(cps, 3, np.array([14.0, 0.0]), nearest), [4, 4])


def test_selection_is_vectorised_over_positions_and_progress():
    cps = straight(4)
    positions = np.array([[44.0, 0.0], [14.0, 0.0]])
    for rule in ("sequential", "nearest"):
        config = CheckpointConfig(selection=rule)
        both = select(cps, np.array([-1, 2]), positions, config)
        assert both.shape == (2, 2)
        for i in range(2):
            np.testing.assert_array_equal(both[i], select(cps, [-1, 2][i], positions[i], config))


def test_features_are_robot_centric_with_x_toward_the_goal():
    cps = for_path(np.array([[0.0, 0.0], [0.0, 40.0]]), CONFIG, GOAL_RADIUS)  # due north
    f = table_features(cps, np.array([0, 1]), np.array([0.0, 0.0]))
    # Goal north: robot-frame x is north, y is west. cps at (0, 15), (0, 30).
    np.testing.assert_allclose(f, [[15.0, 15.0, 0.0, 5.0], [30.0, 30.0, 0.0, 5.0]], atol=1e-12)
    f = table_features(cps, np.array([0]), np.array([3.0, 0.0]))  # 3 m east of the path
    d = math.hypot(3, 15)
    angle = math.atan2(40, -3)
    expected = [-3 * math.cos(angle) + 15 * math.sin(angle), 3 * math.sin(angle) + 15 * math.cos(angle)]
    np.testing.assert_allclose(f[0], [d, *expected, 5.0], atol=1e-9)


def test_settings_are_checked():
    with pytest.raises(ValueError, match="selection"):
        CheckpointConfig(selection="random")
    with pytest.raises(ValueError, match="aim"):
        CheckpointConfig(aim="nearest")


def test_an_episode_s_a_star_path_gives_its_checkpoints():
    grid = np.zeros((600, 800), bool)
    map_record = MapRecord("m", "city", 0.1, grid, 0.0, 0.0, 0.0)
    cells = np.array([(500, c) for c in range(400)] + [(500 - i, 400 + i) for i in range(1, 301)], np.int32)
    episode = EpisodeRecord("m/0", None, map_record, tuple(cells[0]), tuple(cells[-1]), cells, 82.3, 60.0)
    cps = for_episode(episode, CONFIG, GOAL_RADIUS)
    np.testing.assert_allclose(cps.centres, for_path(l_path(), CONFIG, GOAL_RADIUS).centres)


VISIBLE = CheckpointConfig(aim="visible")
ROBOT_RADIUS = 0.3


def around_a_building() -> tuple[Checkpoints, ObstacleField]:
    """A path 10 m east, then 30 m north round the corner of a building (x 7–13.5 m, y 6.5–30 m) on a
    40 m map of 0.1 m cells: c_0, 15 m along, stands 5 m up the north leg, behind the building seen
    from the start."""
    occupied = np.zeros((400, 400), bool)
    occupied[400 - 300 : 400 - 65, 70:135] = True  # row 0 is the north edge
    path = np.array([[5.0, 5.0], [15.0, 5.0], [15.0, 35.0]])
    return for_path(path, CONFIG, GOAL_RADIUS), ObstacleField.from_grid(occupied, 0.1)


def test_visible_aim_keeps_a_checkpoint_in_sight():
    cps, field = around_a_building()
    position = np.array([14.5, 5.0])  # at the corner, c_0 at (15, 10) in the open
    selected = select(cps, -1, position, VISIBLE)
    for aim in (CONFIG, VISIBLE):
        centres, radii = targets(cps, selected, position, aim, field, ROBOT_RADIUS)
        np.testing.assert_allclose(centres, cps.table[0][selected])
        np.testing.assert_allclose(radii, [5.0, 5.0])


def test_visible_aim_is_the_farthest_path_point_in_reach_before_a_hidden_checkpoint():
    cps, field = around_a_building()
    start = np.array([5.0, 5.0])
    selected = select(cps, -1, start, VISIBLE)
    c0 = cps.table[0][selected[0]]
    assert field.min_gap_along(start, c0, ROBOT_RADIUS) <= 0  # the paper's aim: into the wall
    centres, radii = targets(cps, selected, start, VISIBLE, field, ROBOT_RADIUS)
    aim = centres[0]
    assert radii[0] == 0.0 and radii[1] == 5.0
    np.testing.assert_allclose(centres[1], cps.table[0][selected[1]])  # the second slot stays c_1
    assert aim[0] == pytest.approx(15.0) and 5.0 < aim[1] < 6.5  # just round the corner
    assert field.min_gap_along(start, aim, ROBOT_RADIUS) > 0
    farther = aim + np.array([0.0, 0.5])  # the next point of the search along the north leg
    assert field.min_gap_along(start, farther, ROBOT_RADIUS) <= 0


def test_visible_aim_over_candidates_equals_one_position_at_a_time():
    cps, field = around_a_building()
    rng = np.random.default_rng(0)
    positions = np.array([5.0, 5.0]) + rng.uniform(-0.75, 0.75, (81, 2))
    last = rng.integers(-1, 1, 81)
    selected = select(cps, last, positions, VISIBLE)
    centres, radii = targets(cps, selected, positions, VISIBLE, field, ROBOT_RADIUS)
    assert centres.shape == (81, 2, 2) and radii.shape == (81, 2)
    for i in range(0, 81, 8):
        one = targets(cps, selected[i], positions[i], VISIBLE, field, ROBOT_RADIUS)
        np.testing.assert_array_equal(one[0], centres[i])
        np.testing.assert_array_equal(one[1], radii[i])


def test_visible_aim_keeps_the_checkpoint_when_no_path_point_is_in_reach():
    cps, field = around_a_building()
    walled = np.array([10.0, 20.0])  # inside the building: nothing is reached from here
    selected = select(cps, 0, walled, VISIBLE)
    centres, radii = targets(cps, selected, walled, VISIBLE, field, ROBOT_RADIUS)
    np.testing.assert_allclose(centres, cps.table[0][selected])
    np.testing.assert_allclose(radii, [5.0, GOAL_RADIUS])


def test_an_aim_margin_keeps_room_from_the_corner_the_plain_aim_grazes():
    cps, field = around_a_building()
    start = np.array([5.0, 5.0])  # a gap of 1.2 m to the building: the margin applies in full
    selected = select(cps, -1, start, VISIBLE)
    plain = targets(cps, selected, start, VISIBLE, field, ROBOT_RADIUS)[0][0]
    kept = replace(VISIBLE, aim_margin_m=0.5)
    centres, radii = targets(cps, selected, start, kept, field, ROBOT_RADIUS)
    assert radii[0] == 0.0
    assert (
        field.min_gap_along(start, plain, ROBOT_RADIUS)
        < 0.5
        < field.min_gap_along(start, centres[0], ROBOT_RADIUS)
    )
    assert centres[0][1] < plain[1]  # an earlier point of the north leg, or the corner itself


def test_an_aim_margin_still_leads_a_robot_off_the_wall_it_stands_against():
    cps, field = around_a_building()
    against = np.array([11.0, 6.5 - ROBOT_RADIUS - 0.25])  # a hand under the building, c_0 behind it
    gap = float(field.clearance(against[None])[0]) - ROBOT_RADIUS
    assert 0 < gap < 0.5 and field.min_gap_along(against, cps.centres[0], ROBOT_RADIUS) <= 0
    selected = select(cps, -1, against, VISIBLE)
    centres, radii = targets(cps, selected, against, replace(VISIBLE, aim_margin_m=0.5), field, ROBOT_RADIUS)
    assert radii[0] == 0.0  # a path point, not the hidden c_0
    assert field.min_gap_along(against, centres[0], ROBOT_RADIUS) > gap / 2  # half its own gap kept


def test_a_negative_aim_margin_is_refused():
    with pytest.raises(ValueError, match="aim_margin_m"):
        CheckpointConfig(aim="visible", aim_margin_m=-0.1)
