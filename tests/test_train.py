"""Algorithm 1 on a small real Helsinki dataset: schedule, targets, the look-ahead's choice, replay,
parallel collection, resume, and a whole smoke run that leaves a usable model."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from hmp.data import DataSpec
from hmp.errors import TrainError
from hmp.evaluation.evaluate import evaluate
from hmp.learning.collect import EpisodePool, EpisodeTask, Trajectory, collect_parallel, episode_tasks
from hmp.learning.config import HmpConfig, TrainConfig, load_config
from hmp.learning.inference import network_value
from hmp.learning.model import network_from
from hmp.learning.policy import ValuePolicy, explore
from hmp.learning.replay import ReplayMemory
from hmp.learning.saved import policy_source
from hmp.learning.train import Run, td_targets, train
from hmp.sim.config import Discount
from hmp.sim.env import CrowdNavEnv
from pipeline.base.backends import Backend
from pipeline.base.tables import InvalidSetting
from pipeline.frozen.dataset import Dataset

SMOKE = load_config("smoke")


@pytest.fixture(scope="module")
def data(kluuvi_dataset: Dataset) -> DataSpec:
    return DataSpec(kluuvi_dataset.shard_dirs, kluuvi_dataset.splits_path)


def test_epsilon_falls_linearly_from_start_to_end_then_stays() -> None:
    cfg = TrainConfig()
    assert cfg.epsilon(0) == 0.5
    assert cfg.epsilon(12500) == pytest.approx(0.275)
    assert cfg.epsilon(25000) == pytest.approx(0.05) and cfg.epsilon(60000) == pytest.approx(0.05)


def test_td_targets_discount_by_gamma_to_the_dt_v_pref_and_stop_at_the_end(data: DataSpec) -> None:
    env = CrowdNavEnv(data.open(), SMOKE)
    observation, _ = env.reset(seed=0, options={"episode": data.open().episode_ids()[0]})
    memory = ReplayMemory(10, 14, observation["entities"].shape[0], 11)
    states = [observation]
    for _ in range(3):
        states.append(env.step(40)[0])
    stack = {k: np.stack([s[k] for s in states]) for k in states[0]}
    reward = np.array([0.1, -0.2, 0.3, 1.0], np.float32)
    memory.push_episode(stack["robot"], stack["entities"], stack["mask"], reward, True)
    discount = Discount(0.99, 0.25, 3.0).per_step
    assert discount == pytest.approx(0.99**0.75)
    batch = memory.sample(np.random.default_rng(0), 64, discount)
    target = network_from("hmp-drl")
    found = td_targets(target, batch).numpy()
    with torch.no_grad():
        v_next = target(
            *(torch.from_numpy(a) for a in (batch.next_robot, batch.next_entities, batch.next_mask))
        )
    expected = np.where(batch.done, batch.reward, batch.reward + discount * v_next.numpy())
    np.testing.assert_allclose(found, expected, rtol=1e-6)
    assert batch.done.any() and (~batch.done).any()


def test_the_lookahead_picks_the_highest_reward_plus_discounted_value(data: DataSpec) -> None:
    env = CrowdNavEnv(data.open(), HmpConfig())
    env.reset(seed=1, options={"episode": data.open().episode_ids()[0]})
    value = lambda robot, entities: -robot[:, 0] * 0.01 + entities[:, :, 5].min(axis=1) * 0.1  # noqa: E731
    policy = ValuePolicy(value, HmpConfig().discount(0.99))
    look = env.lookahead()
    score = look.reward + 0.99**0.75 * np.where(look.done, 0.0, value(look.robot, look.entities))
    assert policy.act(env) == int(np.argmax(score))
    assert len(set(np.round(score, 9))) > 10  # the choice is not a tie


def test_replay_pairs_each_state_with_its_successor_across_the_wrap() -> None:
    memory = ReplayMemory(7, 1, 1, 1)
    for episode, steps in enumerate((3, 4, 5)):  # 12 rows through a 7-row ring
        robot = (episode * 10 + np.arange(steps, dtype=np.float32))[:, None]
        memory.push_episode(robot, np.zeros((steps, 1, 1)), np.ones((steps, 1), bool), robot[:, 0], True)
    batch = memory.sample(np.random.default_rng(0), 200, 0.9)
    continuing = ~batch.done
    np.testing.assert_array_equal(batch.next_robot[continuing, 0], batch.robot[continuing, 0] + 1)
    assert len(memory) == 7 and set(batch.robot[:, 0].astype(int)) <= {12, 13, 20, 21, 22, 23, 24}


def test_a_timeout_bootstraps_from_the_state_after_it_which_is_never_sampled() -> None:
    """A time limit truncates an episode; the state holds no clock, so its last step is not terminal."""
    memory = ReplayMemory(10, 1, 1, 1)
    robot = np.arange(3, dtype=np.float32)[:, None]
    final = (np.array([99.0], np.float32), np.zeros((1, 1), np.float32), np.ones(1, bool))
    memory.push_episode(
        robot, np.zeros((3, 1, 1)), np.ones((3, 1), bool), np.array([0.0, 0.0, 0.7]), False, final
    )
    batch = memory.sample(np.random.default_rng(0), 300, 0.9)
    assert memory.transitions == 3 and len(memory) == 4
    assert not batch.done.any() and 99.0 not in batch.robot
    last = batch.robot[:, 0] == 2
    assert last.any() and np.all(batch.next_robot[last, 0] == 99.0)
    with pytest.raises(ValueError, match="truncated"):
        memory.push_episode(robot, np.zeros((3, 1, 1)), np.ones((3, 1), bool), np.zeros(3), False)


def test_n_step_samples_sum_the_discounted_rewards_up_to_the_episodes_end_and_bootstrap_after() -> None:
    """Through a wrapping ring: a terminal episode's samples stop at its last reward, a timeout's bootstrap
    from its final state, and the rest from the state n rows ahead, each with γ^k."""
    memory, discount, steps = ReplayMemory(9, 1, 1, 1), 0.5, 3
    final = (np.array([99.0], np.float32), np.zeros((1, 1), np.float32), np.ones(1, bool))
    for start, length, ended in ((0, 4, True), (10, 5, False), (20, 3, True)):  # 4 + 6 + 3 rows through 9
        robot = (start + np.arange(length, dtype=np.float32))[:, None]
        memory.push_episode(robot, np.zeros((length, 1, 1)), np.ones((length, 1), bool),
                            2.0 ** np.arange(length), ended, None if ended else final)  # fmt: skip
    batch = memory.sample(np.random.default_rng(0), 400, discount, steps)
    expected = {  # row: (reward, done, bootstrap row, its discount); episode 0 was overwritten
        10: (1 + 0.5 * 2 + 0.25 * 4, False, 13, 0.125), 11: (2 + 0.5 * 4 + 0.25 * 8, False, 14, 0.125),
        12: (4 + 0.5 * 8 + 0.25 * 16, False, 99, 0.125), 13: (8 + 0.5 * 16, False, 99, 0.25),
        14: (16.0, False, 99, 0.5),
        20: (1 + 0.5 * 2 + 0.25 * 4, True, None, None), 21: (2 + 0.5 * 4, True, None, None),
        22: (4.0, True, None, None),
    }  # fmt: skip
    assert set(batch.robot[:, 0].astype(int)) == set(expected)
    for row, (reward, done, after, scale) in expected.items():
        at = batch.robot[:, 0] == row
        assert np.all(batch.reward[at] == reward) and np.all(batch.done[at] == done), row
        if not done:
            assert np.all(batch.next_robot[at, 0] == after) and np.all(batch.next_discount[at] == scale), row


def test_one_step_samples_are_the_transitions_themselves() -> None:
    memory = ReplayMemory(10, 1, 1, 1)
    robot = np.arange(4, dtype=np.float32)[:, None]
    memory.push_episode(robot, np.zeros((4, 1, 1)), np.ones((4, 1), bool), np.array([1.0, 2, 3, 4]), True)
    batch = memory.sample(np.random.default_rng(0), 100, 0.9)
    np.testing.assert_array_equal(batch.reward, batch.robot[:, 0] + 1)
    np.testing.assert_array_equal(batch.done, batch.robot[:, 0] == 3)
    np.testing.assert_array_equal(batch.next_discount[~batch.done], np.float32(0.9))
    np.testing.assert_array_equal(batch.next_robot[~batch.done, 0], batch.robot[~batch.done, 0] + 1)


def test_replay_survives_a_save_and_load(tmp_path: Path) -> None:
    memory = ReplayMemory(5, 2, 3, 1)
    memory.push_episode(np.ones((3, 2)), np.ones((3, 3, 1)), np.ones((3, 3), bool), np.arange(3.0), True)
    memory.save(tmp_path / "replay.npz")
    loaded = ReplayMemory.load(tmp_path / "replay.npz")
    assert (loaded.head, loaded.size) == (3, 3) and np.array_equal(loaded.reward, memory.reward)
    assert np.array_equal(loaded.sampled, memory.sampled)


def test_discounted_returns_sum_the_future() -> None:
    final = (np.zeros(1), np.zeros((1, 1)), np.zeros(1, bool))
    states = (np.zeros((3, 1)), np.zeros((3, 1, 1)), np.zeros((3, 1), bool))
    t = Trajectory(0, *states, np.array([1.0, 0.0, 2.0]), final, None)
    np.testing.assert_allclose(t.returns(0.5), [1.0 + 0.25 * 2.0, 0.5 * 2.0, 2.0])


def test_parallel_and_serial_collection_give_the_same_transitions(data: DataSpec) -> None:
    torch.manual_seed(0)
    weights = network_from("hmp-drl").state_dict()
    ids = data.open().episode_ids("train")
    tasks = episode_tasks(EpisodePool(ids), 0, 1, 0, 4, lambda _: 0.3)
    serial = collect_parallel(data, SMOKE, weights, tasks, Backend(jobs=1))
    parallel = collect_parallel(data, SMOKE, weights, tasks, Backend(jobs=2))
    assert [t.index for t in serial] == [0, 1, 2, 3]
    for a, b in zip(serial, parallel, strict=True):
        assert a.result == b.result
        for key in ("robot", "entities", "mask", "reward"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    assert isinstance(tasks[0], EpisodeTask) and len({t.seed for t in tasks}) == 4


def final_weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return torch.load(run_dir / "final.pt", weights_only=True)["weights"]


def untimed_log(run_dir: Path) -> list[str]:
    """train.csv without the seconds each round took."""
    return [line.rsplit(",", 1)[0] for line in (run_dir / "train.csv").read_text().splitlines()]


def test_a_smoke_run_resumed_continues_as_if_never_stopped(data: DataSpec, tmp_path: Path) -> None:
    whole = tmp_path / "whole"
    train(data, SMOKE, whole, progress=False)
    short = dataclasses.replace(SMOKE, train=dataclasses.replace(SMOKE.train, rl_episodes=4))
    resumed = tmp_path / "resumed"
    train(data, short, resumed, progress=False)  # stops after the first checkpoint, as if killed there
    train(data, SMOKE, resumed, progress=False)
    for name, tensor in final_weights(whole).items():
        assert torch.equal(tensor, final_weights(resumed)[name]), name
    for name in ("validation.csv", "config.json", "dataset.json"):
        assert (whole / name).read_text() == (resumed / name).read_text(), name
    assert untimed_log(whole) == untimed_log(resumed)


class Killed(Exception):
    """Stands for the run's process being killed."""


def test_a_run_killed_in_imitation_resumes_without_running_the_demonstrations_again(
    data: DataSpec, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    imitation = dataclasses.replace(SMOKE.train, il_epochs=4, il_checkpoint_epochs=2, rl_episodes=0)
    config = dataclasses.replace(SMOKE, train=imitation)
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    train(data, config, whole, progress=False)
    save, collect = Run.save, Run.collect

    def save_then_die(run: Run) -> None:
        save(run)
        if run.phase == "il":
            raise Killed  # just after the checkpoint at epoch 2 of 4

    def only_the_network(run: Run, weights, *args):
        assert weights is not None, "the demonstrations ran again"
        return collect(run, weights, *args)

    monkeypatch.setattr(Run, "save", save_then_die)
    with pytest.raises(Killed):
        train(data, config, killed, progress=False)
    monkeypatch.setattr(Run, "save", save)
    monkeypatch.setattr(Run, "collect", only_the_network)
    run = train(data, config, killed, progress=False)
    assert run.il_epochs_done == 4
    for name, tensor in final_weights(whole).items():
        assert torch.equal(tensor, final_weights(killed)[name]), name
    assert untimed_log(whole) == untimed_log(killed)


def test_a_run_recorded_before_a_setting_existed_resumes_with_its_default(
    data: DataSpec, tmp_path: Path
) -> None:
    short = dataclasses.replace(SMOKE, train=dataclasses.replace(SMOKE.train, rl_episodes=0, il_episodes=1))
    train(data, short, tmp_path, progress=False)
    # An imitation-only run logs its epochs too, though no V-learning round follows to write the log.
    logged = [line.split(",")[0] for line in (tmp_path / "train.csv").read_text().splitlines()[1:]]
    assert logged == ["il-demos", "il", "il"]
    recorded = json.loads((tmp_path / "config.json").read_text())
    del recorded["train"]["exploration"]  # as a run of the version before it
    (tmp_path / "config.json").write_text(json.dumps(recorded))
    train(data, short, tmp_path, progress=False)
    assert json.loads((tmp_path / "config.json").read_text())["train"]["exploration"] == "uniform"


def test_v_learning_settings_may_change_until_v_learning_starts(data: DataSpec, tmp_path: Path) -> None:
    """One imitation, continued by another V-learning protocol: then that protocol is the run's."""
    imitation = dataclasses.replace(SMOKE.train, rl_episodes=0, il_episodes=1)
    train(data, dataclasses.replace(SMOKE, train=imitation), tmp_path, progress=False)
    learning = dataclasses.replace(imitation, rl_episodes=4, exploration="safe", rl_lr=0.002)
    run = train(data, dataclasses.replace(SMOKE, train=learning), tmp_path, progress=False)
    assert run.episodes == 4 and {g["lr"] for g in run.optimiser.param_groups} == {0.002}
    assert json.loads((tmp_path / "config.json").read_text())["train"]["exploration"] == "safe"
    longer = dataclasses.replace(learning, rl_episodes=8)
    for changed in (
        dataclasses.replace(longer, exploration="uniform"),
        dataclasses.replace(longer, rl_lr=0.001),
    ):
        with pytest.raises(TrainError, match="another config"):
            train(data, dataclasses.replace(SMOKE, train=changed), tmp_path, progress=False)


def test_a_smoke_run_leaves_logs_curves_and_a_model_that_evaluates(data: DataSpec, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    run = train(data, SMOKE, run_dir, progress=False)
    assert run.episodes == 8 and run.il_epochs_done == 2
    for name in (
        "config.json",
        "dataset.json",
        "train.csv",
        "validation.csv",
        "curves.png",
        "best.pt",
        "final.pt",
    ):
        assert (run_dir / name).exists(), name
    assert json.loads((run_dir / "config.json").read_text())["train"]["rl_episodes"] == 8
    phases = [line.split(",")[0] for line in (run_dir / "validation.csv").read_text().splitlines()[1:]]
    assert phases == ["init", "il", "rl", "rl"]
    records = evaluate(data, [policy_source(f"net={run_dir / 'final.pt'}")], tmp_path / "eval", SMOKE,
                       split="test", episodes=2, progress=False)  # fmt: skip
    assert len(records["net"]) == 2


def test_a_run_refuses_another_config(data: DataSpec, tmp_path: Path) -> None:
    short = dataclasses.replace(SMOKE, train=dataclasses.replace(SMOKE.train, rl_episodes=0, il_episodes=1))
    train(data, short, tmp_path, progress=False)
    # An imitation-only run logs its epochs too, though no V-learning round follows to write the log.
    logged = [line.split(",")[0] for line in (tmp_path / "train.csv").read_text().splitlines()[1:]]
    assert logged == ["il-demos", "il", "il"]
    other = dataclasses.replace(short, train=dataclasses.replace(short.train, gamma=0.9))
    with pytest.raises(TrainError, match="another config"):
        train(data, other, tmp_path, progress=False)


def test_the_policy_values_pick_the_same_action_as_the_network(data: DataSpec) -> None:
    """The folded float32 inference path against the eval-mode network on real look-ahead candidates:
    the values agree to float32 rounding, so the greedy action is the network's (bf16 was not)."""
    torch.manual_seed(0)
    net = network_from("hmp-drl")
    value = network_value(net)
    env = CrowdNavEnv(data.open(), HmpConfig())
    env.reset(seed=0, options={"episode": data.open().episode_ids()[0]})
    for _ in range(40):
        look = env.lookahead()
        entities = torch.from_numpy(look.entities).float()
        with torch.inference_mode():
            mask = torch.ones(entities.shape[:2], dtype=torch.bool)
            reference = net(torch.from_numpy(look.robot).float(), entities, mask).double().numpy()
        found = value(look.robot, look.entities)
        np.testing.assert_allclose(found, reference, atol=1e-5)
        assert int(np.argmax(found)) == int(np.argmax(reference))
        _, _, terminated, truncated, _ = env.step(int(np.argmax(look.reward)))
        if terminated or truncated:
            break


def test_safe_exploration_draws_only_actions_whose_step_does_not_collide(data: DataSpec) -> None:
    env = CrowdNavEnv(data.open(), HmpConfig())
    env.reset(seed=2, options={"episode": data.open().episode_ids()[0]})
    for _ in range(400):  # walk into trouble: toward the nearest entity, never ending the episode
        look = env.lookahead()
        if look.collision.any():
            break
        nearest = look.entities[:, :, 5].min(axis=1)
        env.step(int(np.argmin(np.where(look.done, np.inf, nearest))))
    colliding = set(np.flatnonzero(look.collision))
    assert 0 < len(colliding) < 81
    rng = np.random.default_rng(0)
    safe = {explore(env, rng, "safe") for _ in range(300)}
    uniform = {explore(env, rng, "uniform") for _ in range(300)}
    assert not safe & colliding and len(safe) > 81 - len(colliding) - 10
    assert uniform & colliding
    with pytest.raises(ValueError, match="exploration"):
        explore(env, rng, "careful")


def test_collecting_while_learning_learns_a_round_behind_and_resumes_exactly(
    data: DataSpec, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``collect_while_learning``: a round's SGD steps run while its episodes are collected, so they see the
    replay memory without them (Algorithm 1's order sees it with them); the run killed at a checkpoint
    resumes to the uninterrupted run's weights."""
    overlapped = dataclasses.replace(
        SMOKE, train=dataclasses.replace(SMOKE.train, collect_while_learning=True)
    )
    seen: dict[str, list[int]] = {}
    td_step = Run.td_step

    def recording(run: Run) -> tuple[float, float]:
        assert run.memory is not None
        seen.setdefault(run.out.name, []).append(run.memory.size)
        return td_step(run)

    monkeypatch.setattr(Run, "td_step", recording)
    for name, config in (("plain", SMOKE), ("whole", overlapped)):
        train(data, config, tmp_path / name, progress=False)
    steps = SMOKE.train.train_batches
    plain, whole = seen["plain"], seen["whole"]
    assert len(plain) == len(whole) == 2 * steps  # two rounds each
    demonstrations = whole[0]
    assert whole[:steps] == [demonstrations] * steps and plain[0] > demonstrations
    assert whole[steps] == plain[0]  # round 2 learns from round 1's episodes, not yet round 2's
    weights = final_weights(tmp_path / "whole"), final_weights(tmp_path / "plain")
    assert any(not torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    short = dataclasses.replace(overlapped, train=dataclasses.replace(overlapped.train, rl_episodes=4))
    train(data, short, tmp_path / "resumed", progress=False)
    train(data, overlapped, tmp_path / "resumed", progress=False)
    for name, tensor in final_weights(tmp_path / "whole").items():
        assert torch.equal(tensor, final_weights(tmp_path / "resumed")[name]), name
    assert untimed_log(tmp_path / "whole") == untimed_log(tmp_path / "resumed")


def test_stored_targets_are_algorithm_2_s_value_computed_when_the_episode_is_pushed(
    data: DataSpec, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``rl_targets = "stored"``: the demonstrations' rows keep their returns, a V-learning row holds
    r_t + γ·V̂(s_(t+1)) from the target network as it was when its episode was pushed (its reward alone at
    the episode's end), and SGD fits exactly those; the default recomputes them from V̂ when sampled."""
    stored = dataclasses.replace(SMOKE, train=dataclasses.replace(SMOKE.train, rl_targets="stored"))
    fitted: list[tuple[np.ndarray, np.ndarray]] = []
    push = Run.stored_targets

    def recording(run: Run, t: Trajectory) -> np.ndarray:
        values = push(run, t)
        after = [
            np.concatenate([s[1:], last[None]])
            for s, last in zip((t.robot, t.entities, t.mask), t.final, strict=True)
        ]
        with torch.no_grad():
            future = run.target(*(torch.from_numpy(a) for a in after)).double().numpy()
        future[-1] = 0.0 if t.terminated(run.train_cfg.timeout_terminal) else future[-1]
        np.testing.assert_allclose(values, t.reward + run.discount * future, rtol=1e-5, atol=1e-6)
        fitted.append((t.reward, values))
        return values

    monkeypatch.setattr(Run, "stored_targets", recording)
    train(data, stored, tmp_path / "stored", progress=False)
    assert len(fitted) == SMOKE.train.rl_episodes  # every V-learning episode's rows, as it was pushed
    memory = ReplayMemory.load(next((tmp_path / "stored" / "checkpoints").glob("replay-*.npz")))
    rows = memory.sampled[: memory.size]
    assert not np.isnan(memory.value[: memory.size][rows]).any()  # every sampled row has its target
    with pytest.raises(InvalidSetting, match="stored targets are one-step"):
        dataclasses.replace(SMOKE.train, rl_targets="stored", rl_return_steps=4)
    weights = final_weights(tmp_path / "stored")
    train(data, SMOKE, tmp_path / "recomputed", progress=False)
    assert any(not torch.equal(w, final_weights(tmp_path / "recomputed")[k]) for k, w in weights.items())


def test_the_untrained_network_is_never_kept_even_when_every_trained_one_scores_below_it(
    data: DataSpec, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The untrained network's validation is the curves' floor (WS 0: it stands until the timeout); a
    trained network that collides more than it succeeds (WS < 0) is still the one ``best.pt`` keeps."""
    import hmp.learning.train as training

    real = training.summarise
    calls: list[int] = []

    class Scored:
        def __init__(self, metrics: object, ws: float) -> None:
            self.metrics, self.ws = metrics, ws

        def row(self) -> dict[str, float]:
            return {**self.metrics.row(), "WS": self.ws}  # type: ignore[attr-defined]

        def __getattr__(self, name: str) -> object:  # the rest as the real metrics
            return getattr(self.metrics, name)

    def summarise(results: object) -> Scored:
        calls.append(1)
        return Scored(real(results), 0.0 if len(calls) == 1 else -0.5 - len(calls))  # init 0, then below

    monkeypatch.setattr(training, "summarise", summarise)
    train(data, SMOKE, tmp_path / "run", progress=False)
    kept = (tmp_path / "run" / "best.pt").read_bytes()
    imitated = sorted((tmp_path / "run" / "checkpoints").glob("model-il-*.pt"))
    assert imitated and kept == imitated[0].read_bytes()  # the first trained one (WS -2.5), not the init
