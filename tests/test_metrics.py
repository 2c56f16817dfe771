"""The paper's metrics on hand-made episode records with known answers."""

from __future__ import annotations

import math

import pytest

from hmp.evaluation.metrics import markdown_table, paired, score_gap, summarise, trial_score, wilson_interval
from hmp.sim.rollout import LETTERS, EpisodeResult


def episode(outcome: str, hit: str | None = None, time_s: float = 60.0, **danger: tuple[float, ...]):
    gaps = dict.fromkeys(LETTERS, 1.0)
    return EpisodeResult(
        "e", outcome, hit, time_s, int(time_s / 0.25), 150.0, gaps, {e: danger.get(e, ()) for e in "ABC"}
    )


def test_rates_times_and_danger_distances_match_the_hand_count() -> None:
    records = [
        episode("success", time_s=60.0, A=(0.1, 0.2)),
        episode("success", time_s=80.0, C=(0.05,)),
        episode("collision", "B", time_s=10.0, B=(0.25,)),
        episode("collision", "C", time_s=20.0),
        episode("timeout", time_s=180.0, A=(0.0,)),
    ]
    m = summarise(records)
    row = m.row()
    assert (row["SR"], row["CR"], row["timeout"]) == (0.4, 0.4, 0.2)
    assert (row["CR(A)"], row["CR(B)"], row["CR(C)"], row["CR(O)"]) == (0.0, 0.2, 0.2, 0.0)
    assert row["Time"] == 70.0  # successes only
    assert row["DD(A)"] == pytest.approx(0.1)  # (0.1 + 0.2 + 0.0) / 3, pooled over episodes
    assert row["DD(B)"] == 0.25 and row["DD(C)"] == 0.05
    assert row["WS"] == pytest.approx(0.4 - 0.0 - 4 * 0.2 - 2 * 0.2 - 0.0)
    assert m.danger_samples == {"A": 3, "B": 1, "C": 1}


def test_each_collision_type_is_weighted_as_the_paper() -> None:
    for letter, weight in {"A": 1.0, "B": 2.0, "C": 4.0, "O": 0.5}.items():
        m = summarise([episode("collision", letter), episode("success")])
        assert m.collision_by_type[letter].value == 0.5
        assert m.weighted_score == pytest.approx(0.5 - weight * 0.5)


def test_no_successes_and_no_danger_give_nan_not_zero() -> None:
    m = summarise([episode("timeout"), episode("collision", "O")])
    assert m.success.value == 0.0 and math.isnan(m.time_s)
    assert all(math.isnan(d) for d in m.danger_m.values())
    assert "—" in markdown_table({"x": m})


def test_wilson_intervals_hold_the_rate_and_stay_in_0_1() -> None:
    assert wilson_interval(0, 10)[0] == 0.0 and 0.0 < wilson_interval(0, 10)[1] < 0.35
    assert wilson_interval(10, 10)[1] == pytest.approx(1.0) and wilson_interval(10, 10)[0] > 0.65
    low, high = wilson_interval(52, 100)
    assert low < 0.52 < high and high - low == pytest.approx(0.19, abs=0.01)  # ±1.96·sqrt(p(1-p)/n)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))


def test_a_paired_comparison_counts_the_discordant_trials_and_gives_mcnemars_exact_p() -> None:
    def results(outcomes: str) -> list[EpisodeResult]:
        names = {"s": "success", "c": "collision", "t": "timeout"}
        return [
            EpisodeResult(f"e{i}", names[o], "O" if o == "c" else None, 10.0, 40)
            for i, o in enumerate(outcomes)
        ]

    first, second = results("sssscttt" + "s" * 12), results("ssssssss" + "s" * 12)
    found = paired(first, second, "success")
    assert (found.only_first, found.only_second, found.trials) == (0, 4, 20)
    assert found.p_value == pytest.approx(2 / 16)  # 4 of 4 discordant pairs one way: 2 · 0.5^4
    assert paired(first, first, "collision").p_value == 1.0
    balanced = paired(results("sc" * 10), results("cs" * 10), "success")
    assert balanced.p_value == pytest.approx(1.0)
    with pytest.raises(ValueError, match="same trials"):
        paired(first, second[1:], "success")


def test_the_weighted_score_is_the_mean_of_trial_scores_and_its_paired_gap_has_an_interval() -> None:
    def trials(*ends: str) -> list[EpisodeResult]:  # an entity letter is a collision with it
        return [episode("collision", e) if e in LETTERS else episode(e) for e in ends] * 25

    first, second = trials("success", "B", "timeout", "O"), trials("success", "success", "C", "timeout")
    for records in (first, second):
        mean = sum(trial_score(r) for r in records) / len(records)
        assert mean == pytest.approx(summarise(records).weighted_score)
    gap = score_gap(first, second)
    ws = summarise(first).weighted_score - summarise(second).weighted_score
    assert gap.difference == pytest.approx(ws) == pytest.approx((1 - 2 - 0.5) / 4 - (2 - 4) / 4)
    low, high = gap.interval
    assert low < gap.difference < high and not gap.apart  # 100 trials: +0.125 ± 0.49
    many = score_gap(first * 20, second * 20)
    assert many.difference == pytest.approx(gap.difference) and many.apart  # 2 000 trials: ± 0.11
    assert many.interval[1] - many.interval[0] == pytest.approx((high - low) / math.sqrt(20), rel=0.02)
    with pytest.raises(ValueError, match="same trials"):
        score_gap(first, second[1:])
