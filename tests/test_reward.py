"""The reward, branch by branch, against values computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmp.sim.entities import EntityType
from hmp.sim.reward import NO_HIT, Outcome, RewardConfig, step_reward

CONFIG = RewardConfig()
DT = 0.25
FAR = np.full(4, np.inf)  # no entity of any type nearby
D_MAX = 200 * math.sqrt(2)


def gaps(**by_letter: float) -> np.ndarray:
    out = FAR.copy()
    for letter, gap in by_letter.items():
        out["ABCO".index(letter)] = gap
    return out


def run(g=FAR, goal=50.0, t=30.0, checkpoints=0):
    return step_reward(CONFIG, g, goal, t, checkpoints, goal_radius_m=0.3, time_limit_s=180.0, dt_s=DT)


def test_nothing_happening_pays_nothing():
    result = run()
    assert result.reward == 0.0 and result.outcome == Outcome.NOTHING and result.hit == NO_HIT
    assert not result.done


def test_timeout_pays_the_proximity_reward():
    result = run(goal=70.0, t=180.0)
    assert result.outcome == Outcome.TIMEOUT
    assert result.reward == pytest.approx(1 - 70.0 / D_MAX)


@pytest.mark.parametrize(("letter", "penalty"), [("A", -1.5), ("B", -2.0), ("C", -2.5), ("O", -1.0)])
def test_a_collision_pays_its_type_s_penalty_plus_the_proximity_reward(letter, penalty):
    result = run(gaps(**{letter: -0.01}), goal=40.0)
    assert result.outcome == Outcome.COLLISION and result.hit == EntityType("ABCO".index(letter))
    assert result.reward == pytest.approx(penalty + 1 - 40.0 / D_MAX)


def test_hitting_two_types_at_once_counts_the_harsher():
    result = run(gaps(A=-0.1, C=-0.05, O=-0.2))
    assert result.hit == EntityType.CHILD


def test_success_pays_r_success_plus_the_time_reward():
    early = run(goal=0.2, t=45.0)
    assert early.outcome == Outcome.SUCCESS and early.reward == pytest.approx(3.0 + 1.0)
    late = run(goal=0.2, t=150.0)
    assert late.reward == pytest.approx(3.0 + (180 - 150) / (180 - 60))


def test_the_time_reward_is_one_then_linear_then_zero():
    late = RewardConfig(time_max_s=240.0)  # R_time past the time limit too: 0 after time_max_s
    paid = [
        float(step_reward(late, gaps(), 0.1, t, 0, goal_radius_m=0.3, time_limit_s=300.0, dt_s=DT).reward)
        for t in (0, 60, 150, 240, 250)
    ]
    np.testing.assert_allclose(np.array(paid) - 3.0, [1, 1, 0.5, 0, 0])


def test_a_checkpoint_pays_r_cp_per_checkpoint():
    assert run(checkpoints=1).reward == pytest.approx(0.3)
    assert run(checkpoints=2).reward == pytest.approx(0.6)
    assert run(goal=0.1, t=40.0, checkpoints=1).reward == pytest.approx(3.0 + 1.0 + 0.3)


@pytest.mark.parametrize(
    ("letter", "gap", "expected"),
    [
        ("A", 0.04, (0.04 - 0.1) * 0.5 * DT),
        ("B", 0.05, (0.05 - 0.2) * 1.0 * DT),
        ("C", 0.15, (0.15 - 0.2) * 1.0 * DT),
        ("O", 0.01, 0.0),  # p_disc(O) = 0
    ],
)
def test_discomfort_for_each_type(letter, gap, expected):
    result = run(gaps(**{letter: gap}))
    assert result.outcome == Outcome.NOTHING
    assert result.reward == pytest.approx(expected)


def test_discomfort_only_inside_each_type_s_own_distance():
    assert run(gaps(A=0.15)).reward == 0.0  # beyond A's 0.1 m, although inside B's and C's
    assert run(gaps(B=0.15)).reward == pytest.approx((0.15 - 0.2) * DT)


def test_discomfort_takes_the_closest_type_inside_its_distance():
    assert run(gaps(A=0.02, C=0.15)).reward == pytest.approx((0.02 - 0.1) * 0.5 * DT)
    assert run(gaps(A=0.09, B=0.05)).reward == pytest.approx((0.05 - 0.2) * 1.0 * DT)


def test_terminal_steps_carry_no_discomfort():
    result = run(gaps(A=0.05), goal=0.1, t=40.0)
    assert result.outcome == Outcome.SUCCESS and result.reward == pytest.approx(4.0)


def test_timeout_comes_before_collision_and_success():
    result = run(gaps(C=-0.1), goal=0.1, t=180.0)
    assert result.outcome == Outcome.TIMEOUT and result.hit == NO_HIT


def test_collision_comes_before_success():
    assert run(gaps(B=-0.1), goal=0.1).outcome == Outcome.COLLISION


def test_the_reward_is_vectorised_over_the_81_actions():
    rng = np.random.default_rng(0)
    g = rng.uniform(-0.05, 0.4, size=(81, 4))
    goal = rng.uniform(0.0, 2.0, size=81)
    cps = rng.integers(0, 2, size=81)
    many = step_reward(CONFIG, g, goal, 30.0, cps, goal_radius_m=0.3, time_limit_s=180.0, dt_s=DT)
    assert many.reward.shape == many.outcome.shape == many.hit.shape == (81,)
    for i in range(81):
        one = run(g[i], goal[i], 30.0, cps[i])
        assert many.reward[i] == pytest.approx(float(one.reward))
        assert many.outcome[i] == one.outcome and many.hit[i] == one.hit


def test_config_arrays_follow_the_entity_order():
    np.testing.assert_allclose(CONFIG.collision_penalties, [-1.5, -2.0, -2.5, -1.0])
    np.testing.assert_allclose(CONFIG.discomfort_distances_m, [0.1, 0.2, 0.2, 0.0])
    np.testing.assert_allclose(CONFIG.discomfort_factors, [0.5, 1.0, 1.0, 0.0])


def test_settings_are_checked():
    with pytest.raises(ValueError, match="time_good_s"):
        RewardConfig(time_good_s=200.0)
