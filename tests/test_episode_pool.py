"""Which train episodes a run draws: every episode alike by default, or cities weighted by their size."""

from collections import Counter

import numpy as np
import pytest

from hmp.learning.collect import EpisodePool, episode_tasks
from hmp.learning.config import InvalidSetting, TrainConfig
from pipeline.frozen.dataset import city_of

IDS = [f"vaduz/r{i:04d}c0000/0" for i in range(90)] + [f"london/r{i:04d}c0000/0" for i in range(10)]


def city_shares(pool: EpisodePool, draws: int = 20_000) -> dict[str, float]:
    tasks = episode_tasks(pool, 3, 1, 0, draws, lambda _: 0.0)
    counts = Counter(city_of(t.episode_id) for t in tasks)
    return {city: n / draws for city, n in counts.items()}


def test_weighting_0_draws_exactly_as_runs_did_before_it_existed() -> None:
    pool = EpisodePool.by_city(IDS, 0.0)
    assert pool.weights is None
    for index, task in enumerate(episode_tasks(pool, 3, 1, 0, 50, lambda _: 0.0)):
        rng = np.random.default_rng([3, 1, index])  # the draw of episode_tasks before the pool
        assert task.episode_id == IDS[int(rng.integers(len(IDS)))]


def test_weighting_1_draws_every_city_alike_and_every_episode_of_a_city_alike() -> None:
    shares = city_shares(EpisodePool.by_city(IDS, 1.0))
    assert shares == pytest.approx({"vaduz": 0.5, "london": 0.5}, abs=0.02)
    assert city_shares(EpisodePool.by_city(IDS, 0.0))["vaduz"] == pytest.approx(0.9, abs=0.01)
    weights = EpisodePool.by_city(IDS, 1.0).weights
    assert weights is not None and np.allclose(weights[:90], 1 / 180) and np.allclose(weights[90:], 1 / 20)


def test_a_weighting_between_tempers_a_city_share_as_its_size_to_the_power_one_minus_it() -> None:
    shares = city_shares(EpisodePool.by_city(IDS, 0.5))
    expected = 90**0.5 / (90**0.5 + 10**0.5)  # a city's share ∝ n · n^−0.5
    assert shares["vaduz"] == pytest.approx(expected, abs=0.02)


@pytest.mark.parametrize("value", [-0.1, 1.5])
def test_a_weighting_outside_0_to_1_is_refused_by_name(value: float) -> None:
    with pytest.raises(InvalidSetting, match="city_weighting"):
        TrainConfig(city_weighting=value)
