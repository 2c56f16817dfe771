"""The paper's metrics on hand-made episode records with known answers."""

from __future__ import annotations

import math

import pytest

from hmp.evaluation.metrics import markdown_table, paired, summarise, wilson_interval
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
