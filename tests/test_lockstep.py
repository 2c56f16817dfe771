"""Lockstep environments and the device setting, on the small real Kluuvi dataset: batched values
equal each scene's own bit for bit, so lockstep collection, evaluation and training give what one episode
at a time gives, and the device path runs on the CPU."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from hmp.data import DataSpec
from hmp.errors import DeviceError
from hmp.evaluation.evaluate import evaluate, run_chunk
from hmp.learning.collect import EpisodePool, collect, episode_tasks
from hmp.learning.config import RUNTIMES, HmpConfig, load_config
from hmp.learning.device import resolve_device
from hmp.learning.inference import network_value
from hmp.learning.model import network_from
from hmp.learning.saved import TrainedPolicy, save_model
from hmp.learning.train import train
from hmp.sim.env import CrowdNavEnv
from hmp.sim.lockstep import BatchedValue, run_lockstep
from pipeline.base.backends import Backend
from pipeline.base.tables import InvalidSetting
from pipeline.frozen.dataset import Dataset

SMOKE = load_config("smoke")


def with_train(config: HmpConfig, **changes: object) -> HmpConfig:
    return dataclasses.replace(config, train=dataclasses.replace(config.train, **changes))


@pytest.fixture(scope="module")
def data(kluuvi_dataset: Dataset) -> DataSpec:
    return DataSpec(kluuvi_dataset.shard_dirs, kluuvi_dataset.splits_path)


@pytest.fixture(scope="module")
def weights() -> dict[str, torch.Tensor]:
    torch.manual_seed(3)
    return network_from("hmp-drl").state_dict()


def look_aheads(data: DataSpec, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Candidates of real states: the first steps of several episodes, walking straight on."""
    env = CrowdNavEnv(data.open(), SMOKE)
    scenes = []
    for i, episode in enumerate(data.open().episode_ids()[:count]):
        env.reset(seed=i, options={"episode": episode})
        for _ in range(i):
            env.step(len(env.actions) - 1)
        look = env.lookahead()
        scenes.append((look.robot, look.entities))
    return scenes


@pytest.mark.parametrize("runtime", RUNTIMES)
def test_values_of_many_scenes_equal_each_scenes_own_bit_for_bit(data: DataSpec, weights, runtime) -> None:
    values = network_value(network_from("hmp-drl", weights), runtime=runtime)
    scenes = look_aheads(data, 6)
    scenes.append((scenes[0][0], np.zeros((81, 0, 11))))  # a scene that senses nothing
    scenes.append(scenes[1])  # two scenes of one entity count: one pass together
    rows = {entities.shape[1] for _, entities in scenes}
    assert len(rows) > 2, "the scenes should differ in their entity rows"
    together = values.many(scenes)
    for (robot, entities), batched in zip(scenes, together, strict=True):
        assert np.array_equal(batched, values(robot, entities))


def assert_same_trajectories(one, other) -> None:
    assert [t.index for t in one] == [t.index for t in other]
    for a, b in zip(one, other, strict=True):
        assert a.result == b.result
        for key in ("robot", "entities", "mask", "reward"):
            assert np.array_equal(getattr(a, key), getattr(b, key)), key
        assert (a.choices is None) == (b.choices is None)
        if a.choices is not None:
            for key in ("robot", "reward", "action", "positions"):
                assert np.array_equal(getattr(a.choices, key), getattr(b.choices, key)), key


def test_lockstep_collection_gives_the_same_episodes_as_one_at_a_time(data: DataSpec, weights) -> None:
    tasks = episode_tasks(EpisodePool(data.open().episode_ids("train")), 0, 1, 0, 6, lambda _: 0.3)
    alone = collect(data, SMOKE, weights, tasks)
    assert_same_trajectories(alone, collect(data, with_train(SMOKE, envs_per_worker=4), weights, tasks))
    assert len({t.result.steps for t in alone}) > 1, "episodes of different lengths leave lanes at odd times"
    # DAgger's collection: the network drives while the ORCA robot labels every second state.
    dagger = collect(data, SMOKE, weights, tasks[:3], label_stride=2)
    lanes = with_train(SMOKE, envs_per_worker=3)
    assert_same_trajectories(dagger, collect(data, lanes, weights, tasks[:3], label_stride=2))


def test_lockstep_evaluation_gives_the_same_records(data: DataSpec, weights, tmp_path: Path) -> None:
    model = tmp_path / "model.pt"
    save_model(model, network_from("hmp-drl", weights), SMOKE)
    policy = TrainedPolicy("random", model)
    episodes = data.open().episode_ids()[:5]
    alone = run_chunk(data, SMOKE, policy, episodes, seed=1)
    assert run_chunk(data, SMOKE, policy, episodes, seed=1, lanes=3) == alone
    # Through evaluate: chunks gathered into work items of 4 episodes, written back chunk by chunk.
    serial = Backend(jobs=1)
    one = evaluate(data, [policy], tmp_path / "one", SMOKE, split=None, backend=serial, progress=False)
    four = evaluate(
        data, [policy], tmp_path / "four", SMOKE, split=None, backend=serial, progress=False, lanes=4
    )
    assert four == one


class Broken:
    """Values that fail, as a device out of memory would."""

    def many(self, scenes):
        raise RuntimeError("out of memory")


def test_a_failing_batch_fails_every_waiting_episode_instead_of_hanging(data: DataSpec) -> None:
    batched = BatchedValue(Broken())  # type: ignore[arg-type]
    envs = [CrowdNavEnv(data.open(), SMOKE) for _ in range(3)]

    def episode(env: CrowdNavEnv, seed: int) -> None:
        env.reset(seed=seed, options={"episode": data.open().episode_ids()[0]})
        look = env.lookahead()
        batched(look.robot, look.entities)

    with pytest.raises(RuntimeError, match="out of memory"):
        run_lockstep(episode, list(range(5)), envs, batched)


def test_auto_is_cuda_where_there_is_one_and_the_cpu_elsewhere() -> None:
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        with pytest.raises(DeviceError, match="no CUDA device"):
            resolve_device("cuda")
    with pytest.raises(DeviceError, match="one of cpu, cuda, auto"):
        resolve_device("tpu")
    with pytest.raises(InvalidSetting, match="device"):
        with_train(SMOKE, device="gpu")
    with pytest.raises(InvalidSetting, match="envs_per_worker"):
        with_train(SMOKE, envs_per_worker=0)


def test_a_smoke_run_through_the_device_path_and_lockstep_equals_the_plain_one(
    data: DataSpec, tmp_path: Path
) -> None:
    """``device = "auto"`` with lockstep runs the code a GPU would (every tensor moved with ``.to``); here it
    lands on the CPU, and must then give the plain run's weights and logs exactly."""
    plain, routed = tmp_path / "plain", tmp_path / "routed"
    train(data, SMOKE, plain, progress=False)
    train(data, with_train(SMOKE, device="auto", envs_per_worker=2), routed, progress=False)
    one = torch.load(plain / "final.pt", weights_only=True)["weights"]
    other = torch.load(routed / "final.pt", weights_only=True)["weights"]
    assert all(torch.equal(one[name], other[name]) for name in one)
    assert (plain / "validation.csv").read_text() == (routed / "validation.csv").read_text()


def test_only_the_device_module_calls_on_cuda() -> None:
    """Device-agnostic code: tensors move with ``.to(device)``; CUDA is named in hmp/learning/device.py."""
    package = Path(__file__).resolve().parents[1] / "hmp"
    calls = ("torch.cuda", ".cuda(", 'device("cuda', "device('cuda")
    offenders = [
        f"{path.relative_to(package.parent)}:{number}"
        for path in sorted(package.rglob("*.py"))
        if path.name != "device.py"
        for number, line in enumerate(path.read_text().splitlines(), 1)
        if any(call in line for call in calls)
    ]
    assert offenders == []
