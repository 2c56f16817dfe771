"""The reward, case by case, against numbers worked by hand from the paper's equations (i*, R_time, R_prox,
R_terminal, R_checkpoint, R_discomfort) with its constants: R_success 3, R_cp 0.3, R_coll O −1.0, A −1.5,
B −2.0, C −2.5, d_disc A 0.1, B 0.2, C 0.2 m, p_disc O 0, A 0.5, B 1, C 1, Δt 0.25 s.

Every episode below has r = 0.3 m, d_max = 100 m (its start–goal distance), t_pref = 60 s, t_max = 180 s.
"""

from __future__ import annotations

import numpy as np
import pytest

from hmp.sim.entities import EntityType
from hmp.sim.reward import NO_HIT, Outcome, RewardConfig, step_reward, time_reward

CONFIG = RewardConfig()  # t_max = 180 s
DT = 0.25
FAR = np.full(4, np.inf)  # no entity of any type nearby


def gaps(**by_letter: float) -> np.ndarray:
    out = FAR.copy()
    for letter, gap in by_letter.items():
        out["ABCO".index(letter)] = gap
    return out


def run(g=FAR, goal=50.0, t=30.0, entered=False, config=CONFIG):
    return step_reward(
        config, g, goal, t, entered, goal_radius_m=0.3, start_goal_m=100.0, time_pref_s=60.0, dt_s=DT
    )


def test_nothing_happening_pays_nothing():
    result = run()
    assert result.reward == 0.0 and result.outcome == Outcome.NOTHING and result.hit == NO_HIT
    assert not result.done


def test_a_timeout_pays_the_proximity_reward_of_the_episode_s_own_distance():
    # R_prox = 1 − d_g / d_max = 1 − 70 / 100
    result = run(goal=70.0, t=180.0)
    assert result.outcome == Outcome.TIMEOUT and result.reward == pytest.approx(0.30)


def test_a_wall_hit_near_the_start_costs_about_the_full_penalty():
    # 99 m from the goal on a 100 m episode: R_coll(O) + R_prox = −1.0 + 0.01 (a map-diagonal d_max of
    # 282.8 m would have paid −1.0 + 0.65)
    result = run(gaps(O=-0.01), goal=99.0)
    assert result.outcome == Outcome.COLLISION and result.reward == pytest.approx(-0.99)


@pytest.mark.parametrize(("letter", "penalty"), [("A", -1.5), ("B", -2.0), ("C", -2.5), ("O", -1.0)])
def test_a_collision_pays_its_type_s_penalty_plus_the_proximity_reward(letter, penalty):
    # at 40 m from the goal: R_prox = 0.6
    result = run(gaps(**{letter: -0.01}), goal=40.0)
    assert result.outcome == Outcome.COLLISION and result.hit == EntityType("ABCO".index(letter))
    assert result.reward == pytest.approx(penalty + 0.6)


def test_a_collision_is_a_gap_of_zero_or_less():
    touching = run(gaps(A=0.0), goal=40.0)
    assert touching.outcome == Outcome.COLLISION and touching.reward == pytest.approx(-1.5 + 0.6)
    assert run(gaps(A=1e-9), goal=40.0).outcome == Outcome.NOTHING


def test_two_collisions_charge_the_closest_type_not_the_harshest():
    # O at −0.2 m is i*, so R_coll(O) = −1.0, though the child (−2.5) is hit too; R_prox = 0.5
    result = run(gaps(A=-0.1, C=-0.05, O=-0.2))
    assert result.hit == EntityType.OBSTACLE and result.reward == pytest.approx(-1.0 + 0.5)


def test_success_pays_r_success_plus_the_time_reward():
    early = run(goal=0.2, t=45.0)  # before t_pref: R_time = 1
    assert early.outcome == Outcome.SUCCESS and early.reward == pytest.approx(3.0 + 1.0)
    late = run(goal=0.2, t=150.0)  # (180 − 150) / (180 − 60) = 0.25
    assert late.reward == pytest.approx(3.0 + 0.25)


def test_success_is_within_the_robot_radius_inclusive():
    assert run(goal=0.3, t=45.0).outcome == Outcome.SUCCESS
    assert run(goal=0.3 + 1e-9, t=45.0).outcome == Outcome.NOTHING


def test_a_robot_at_the_goal_at_t_max_succeeds_and_one_short_of_it_times_out():
    at_goal = run(goal=0.2, t=180.0)  # R_time(t_max) = 0
    assert at_goal.outcome == Outcome.SUCCESS and at_goal.reward == pytest.approx(3.0)
    short = run(goal=0.5, t=180.0)  # R_prox = 1 − 0.5 / 100
    assert short.outcome == Outcome.TIMEOUT and short.reward == pytest.approx(0.995)


def test_the_time_reward_is_one_then_linear_then_zero():
    paid = [time_reward(t, 60.0, 240.0) for t in (0.0, 59.9, 60.0, 150.0, 240.0, 250.0)]
    np.testing.assert_allclose(paid, [1, 1, 1, 0.5, 0, 0])


def test_t_pref_is_the_path_at_v_pref_unless_set():
    assert CONFIG.time_pref_for(356.0, 300.0, 3.0) == pytest.approx(356.0 / 3.0)  # 118.7 s: R_time 1 to there
    assert CONFIG.time_pref_for(900.0, 800.0, 3.0) == 180.0  # never past t_max
    assert RewardConfig(time_pref_s=60.0).time_pref_for(356.0, 300.0, 3.0) == 60.0
    # a policy without a global path: the straight start-goal distance, never the path's length
    assert RewardConfig(time_pref_from="goal").time_pref_for(356.0, 300.0, 3.0) == pytest.approx(100.0)


def test_a_checkpoint_pays_r_cp():
    assert run(entered=True).reward == pytest.approx(0.3)
    assert run(goal=0.1, t=40.0, entered=True).reward == pytest.approx(3.0 + 1.0 + 0.3)


@pytest.mark.parametrize(
    ("letter", "gap", "expected"),
    [
        ("A", 0.04, (0.04 - 0.1) * 0.5 * 0.25),  # −0.0075
        ("B", 0.05, (0.05 - 0.2) * 1.0 * 0.25),  # −0.0375
        ("C", 0.15, (0.15 - 0.2) * 1.0 * 0.25),  # −0.0125
        ("O", 0.01, 0.0),  # p_disc(O) = 0
    ],
)
def test_discomfort_for_each_type(letter, gap, expected):
    result = run(gaps(**{letter: gap}))
    assert result.outcome == Outcome.NOTHING
    assert result.reward == pytest.approx(expected)


def test_discomfort_only_inside_the_closest_type_s_own_distance():
    assert run(gaps(A=0.15)).reward == 0.0  # beyond A's 0.1 m, although inside B's and C's
    assert run(gaps(B=0.15)).reward == pytest.approx((0.15 - 0.2) * 0.25)


def test_discomfort_is_the_closest_type_s_alone():
    # the obstacle at 0.01 m is i*, p_disc(O) = 0: nothing, though the child at 0.1 m is inside its 0.2 m
    assert run(gaps(O=0.01, C=0.1)).reward == 0.0
    # the adult at 0.09 m is i*, inside its 0.1 m: (0.09 − 0.1) · 0.5 · 0.25; the bicycle at 0.12 m is
    # farther, so it does not count even though 0.12 < d_disc(B)
    assert run(gaps(A=0.09, B=0.12)).reward == pytest.approx(-0.00125)
    # the bicycle at 0.05 m is i*: (0.05 − 0.2) · 1 · 0.25
    assert run(gaps(A=0.09, B=0.05)).reward == pytest.approx(-0.0375)


def test_discomfort_is_paid_on_success_and_timeout_steps_too():
    success = run(gaps(A=0.05), goal=0.1, t=40.0)  # 3 + 1 + (0.05 − 0.1) · 0.5 · 0.25
    assert success.outcome == Outcome.SUCCESS and success.reward == pytest.approx(4.0 - 0.00625)
    timeout = run(gaps(C=0.1), goal=70.0, t=180.0)  # 0.3 + (0.1 − 0.2) · 1 · 0.25
    assert timeout.outcome == Outcome.TIMEOUT and timeout.reward == pytest.approx(0.3 - 0.025)


def test_a_collision_step_carries_no_discomfort():
    # the child touching (gap 0) is i*: R_coll(C) + R_prox, and d_min > 0 fails for discomfort
    result = run(gaps(C=0.0, B=0.1), goal=40.0)
    assert result.reward == pytest.approx(-2.5 + 0.6)


def test_timeout_comes_before_collision_and_success():
    result = run(gaps(C=-0.1), goal=0.5, t=180.0)
    assert result.outcome == Outcome.TIMEOUT and result.hit == NO_HIT


def test_collision_comes_before_success():
    assert run(gaps(B=-0.1), goal=0.1).outcome == Outcome.COLLISION


def test_the_reward_is_vectorised_over_the_81_actions():
    rng = np.random.default_rng(0)
    g = rng.uniform(-0.05, 0.4, size=(81, 4))
    goal = rng.uniform(0.0, 2.0, size=81)
    entered = rng.integers(0, 2, size=81).astype(bool)
    many = step_reward(
        CONFIG, g, goal, 30.0, entered, goal_radius_m=0.3, start_goal_m=100.0, time_pref_s=60.0, dt_s=DT
    )
    assert many.reward.shape == many.outcome.shape == many.hit.shape == (81,)
    for i in range(81):
        one = run(g[i], goal[i], 30.0, entered[i])
        assert many.reward[i] == pytest.approx(float(one.reward))
        assert many.outcome[i] == one.outcome and many.hit[i] == one.hit


def test_config_arrays_follow_the_entity_order():
    np.testing.assert_allclose(CONFIG.collision_penalties, [-1.5, -2.0, -2.5, -1.0])
    np.testing.assert_allclose(CONFIG.discomfort_distances_m, [0.1, 0.2, 0.2, 0.0])
    np.testing.assert_allclose(CONFIG.discomfort_factors, [0.5, 1.0, 1.0, 0.0])


def test_settings_are_checked():
    with pytest.raises(ValueError, match="time_pref_s"):
        RewardConfig(time_pref_s=200.0)
    with pytest.raises(ValueError, match="time_max_s"):
        RewardConfig(time_max_s=0.0)


# -- the faithful baselines' rewards, as configs/baselines/ lay them over the protocol --------------------


def baseline_reward(name: str) -> RewardConfig:
    from hmp.learning.config import load_config

    return load_config("protocol", f"baselines/{name}").reward


@pytest.mark.parametrize(
    ("case", "expected"),
    [
        # CrowdNav's SARL: success 1 whatever the time (no R_time), at t = 30 and at t = 170
        ({"goal": 0.2, "t": 30.0}, (Outcome.SUCCESS, 1.0)),
        ({"goal": 0.2, "t": 170.0}, (Outcome.SUCCESS, 1.0)),
        # a collision −0.25 for any entity, no R_prox (40 m from the goal would have paid +0.6)
        ({"g": gaps(C=-0.01), "goal": 40.0}, (Outcome.COLLISION, -0.25)),
        ({"g": gaps(O=-0.01), "goal": 40.0}, (Outcome.COLLISION, -0.25)),
        # a timeout pays 0 (R_prox would be 0.3)
        ({"goal": 70.0, "t": 180.0}, (Outcome.TIMEOUT, 0.0)),
        # discomfort (d − 0.2)·0.5·Δt for every type alike: 0.1 m from a wall, (0.1 − 0.2)·0.5·0.25
        ({"g": gaps(O=0.1)}, (Outcome.NOTHING, -0.0125)),
        ({"g": gaps(A=0.15)}, (Outcome.NOTHING, -0.00625)),
        # no checkpoint reward
        ({"entered": True}, (Outcome.NOTHING, 0.0)),
    ],
)
def test_sarl_s_own_reward_is_crowdnav_s(case, expected):
    result = run(**case, config=baseline_reward("sarl"))
    assert (result.outcome, float(result.reward)) == (expected[0], pytest.approx(expected[1]))


@pytest.mark.parametrize(
    ("case", "expected"),
    [
        # EB-CADRL's: the paper's reward without R_cp: a checkpoint entered pays nothing
        ({"entered": True}, (Outcome.NOTHING, 0.0)),
        # R_success + R_time, R_coll by type + R_prox, R_prox on a timeout, as HMP-DRL's
        ({"goal": 0.2, "t": 120.0}, (Outcome.SUCCESS, 3.5)),
        ({"g": gaps(C=-0.01), "goal": 40.0}, (Outcome.COLLISION, -1.9)),
        ({"goal": 70.0, "t": 180.0}, (Outcome.TIMEOUT, 0.3)),
        # child discomfort (0.1 − 0.2)·1·0.25; none for a wall (the protocol's d_disc(O) = 0.2 is HMP-DRL's)
        ({"g": gaps(C=0.1)}, (Outcome.NOTHING, -0.025)),
        ({"g": gaps(O=0.1)}, (Outcome.NOTHING, 0.0)),
    ],
)
def test_eb_cadrl_s_own_reward_is_the_paper_s_without_the_checkpoint_term(case, expected):
    assert baseline_reward("eb-cadrl").time_pref_from == "goal"  # its t_pref holds no path either
    result = run(**case, config=baseline_reward("eb-cadrl"))
    assert (result.outcome, float(result.reward)) == (expected[0], pytest.approx(expected[1]))
