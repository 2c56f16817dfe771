"""Training a value network: imitation learning from ORCA, then deep V-learning (the paper's Algorithm 1).

Read top to bottom, :func:`train` is Algorithm 1:

1. imitation learning: the ORCA robot (:class:`hmp.sim.controllers.OrcaRobot`) drives ``il_episodes``
   train-split episodes; each visited state's value target is its discounted return
   Σ_k γ^(k·Δt·v_pref)·r_(t+k); ``il_epochs`` passes of SGD fit V to them, and the demonstrations seed the
   replay memory;
2. deep V-learning, in rounds: ``episodes_per_round`` episodes are run in parallel by joblib workers, each
   with the current weights, its own seed and the round's ε (linear decay); their transitions enter the
   replay memory; ``train_batches`` SGD steps fit V(s_t) to r_t + γ^(Δt·v_pref)·V̂(s_(t+1)) from the target
   network V̂ (r_t alone where the step ended the episode); V̂ takes the weights every
   ``target_update_episodes`` episodes;
3. every ``validation_interval`` episodes the greedy policy runs the val split (:mod:`hmp.evaluation.evaluate`) and
   the weights with the best weighted score are kept as ``best.pt``.

Everything random is a function of the run seed and a counter (an episode's map, crowd and exploration
come from the seed and the episode's index; batch sampling from a saved generator), so a run killed and
started again continues exactly as if it had never stopped: the last checkpoint holds the weights, the
optimiser, the target network, the replay memory, the generators and the counters, and later rounds are
redone identically (a run killed during imitation takes its demonstrations back from the replay memory).
Workers (loky on this machine, Dask across machines) return whole episodes; serial and parallel collection
give the same transitions.

Run directory: ``config.json`` (the config it ran with), ``dataset.json`` (the manifest hashes it trained
on: a different dataset is refused on resume), ``train.csv`` and ``validation.csv``, ``curves.png``,
``checkpoints/`` (``state.pt`` + ``replay-*.npz`` to resume, ``model-<episodes>.pt`` per validation),
``best.pt`` and ``final.pt`` (what ``python -m hmp evaluate NAME=FILE`` takes), ``validation/`` (records).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from hmp.config import HmpConfig, with_defaults
from hmp.errors import HmpError
from hmp.evaluation.evaluate import DataSpec, PolicySpec, evaluate
from hmp.evaluation.metrics import TABLE_ROWS, summarise
from hmp.learning.model import ValueNetwork, candidate_values, fold_for_inference, preset
from hmp.learning.policy import ValuePolicy, step_discount
from hmp.learning.replay import Batch, ReplayMemory
from hmp.sim.controllers import OrcaRobot
from hmp.sim.env import CrowdNavEnv
from hmp.sim.rollout import EpisodeResult, Observation, run_episode
from pipeline.dataset import Dataset
from pipeline.jobs.atomic import atomic_path, write_bytes, write_json
from pipeline.jobs.backends import Backend, parallel, session


class TrainError(HmpError):
    """A run cannot start or resume as asked (another dataset, another config, an empty split)."""


# -- episodes --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeTask:
    """One episode to collect: which, with what crowd seed and exploration."""

    index: int
    """Its number in the run's phase (imitation or V-learning): fixes its map, crowd and exploration."""
    episode_id: str
    seed: int
    epsilon: float


@dataclass
class Trajectory:
    """One collected episode: the states before each action, the rewards, the state after the last step,
    and how it ended."""

    index: int
    robot: np.ndarray
    entities: np.ndarray
    mask: np.ndarray
    reward: np.ndarray
    final: tuple[np.ndarray, np.ndarray, np.ndarray]
    """Robot, entities and mask after the last step: what a truncated episode bootstraps from."""
    result: EpisodeResult

    @property
    def terminated(self) -> bool:
        """Ended by success or collision; a timeout only truncates it (see :mod:`hmp.learning.replay`)."""
        return self.result.outcome != "timeout"

    def push_to(self, memory: ReplayMemory) -> None:
        memory.push_episode(self.robot, self.entities, self.mask, self.reward, self.terminated, self.final)

    def returns(self, discount: float) -> np.ndarray:
        """Discounted returns Σ_k discount^k · r_(t+k): the imitation targets."""
        return discounted_returns(self.reward, np.arange(len(self.reward)) == len(self.reward) - 1, discount)


def discounted_returns(reward: np.ndarray, last: np.ndarray, discount: float) -> np.ndarray:
    """Σ_k discount^k · r_(t+k) up to the end of each row's episode, the rows where ``last`` ending one."""
    out = np.empty(len(reward))
    running = 0.0
    for t in range(len(reward) - 1, -1, -1):
        running = reward[t] + discount * (0.0 if last[t] else running)
        out[t] = running
    return out


def demonstrations_in(memory: ReplayMemory, discount: float) -> tuple[np.ndarray, ...] | None:
    """The imitation examples (robot, entities, mask, return) back from a memory that holds only the
    demonstrations, as they were pushed; None if the ring is full, so some may be gone. Resuming in the
    middle of imitation reads them here instead of running the demonstrations again."""
    if memory.size >= memory.capacity:
        return None
    rows = slice(0, memory.size)
    sampled = memory.sampled[rows]
    last = memory.done[rows] | np.append(~sampled[1:], True)  # a terminal row, or before a bootstrap row
    returns = discounted_returns(memory.reward[rows], last, discount)
    states = (memory.robot[rows], memory.entities[rows], memory.mask[rows])
    return (*(a[sampled] for a in states), returns[sampled].astype(np.float32))


class Recorder:
    """An :class:`~hmp.sim.rollout.Observer` keeping the observation before every action and its reward."""

    def __init__(self) -> None:
        self.observations: list[Observation] = []
        self.rewards: list[float] = []

    def started(self, env: CrowdNavEnv, observation: Observation) -> None:
        self.observations = [observation]
        self.rewards = []

    def stepped(
        self, env: CrowdNavEnv, observation: Observation, reward: float, info: dict[str, Any], done: bool
    ) -> None:
        self.rewards.append(reward)
        self.observations.append(observation)  # the last one is the state after the last step

    def trajectory(self, index: int, result: EpisodeResult) -> Trajectory:
        def stack(key: str, dtype: type) -> np.ndarray:
            return np.stack([o[key] for o in self.observations[:-1]]).astype(dtype)

        last = self.observations[-1]
        final = (
            last["robot"].astype(np.float32),
            last["entities"].astype(np.float32),
            last["mask"].astype(bool),
        )
        reward = np.asarray(self.rewards, np.float32)
        return Trajectory(index, stack("robot", np.float32), stack("entities", np.float32),
                          stack("mask", bool), reward, final, result)  # fmt: skip


def episode_tasks(
    ids: Sequence[str], seed: int, phase: int, start: int, count: int, epsilon: Callable[[int], float]
) -> list[EpisodeTask]:
    """Tasks ``start .. start + count − 1`` of a phase (0 imitation, 1 V-learning), each its own draw."""
    tasks = []
    for index in range(start, start + count):
        rng = np.random.default_rng([seed, phase, index])
        episode_id = ids[int(rng.integers(len(ids)))]
        tasks.append(EpisodeTask(index, episode_id, int(rng.integers(2**63)), epsilon(index)))
    return tasks


_ENVS: dict[tuple[DataSpec, HmpConfig], CrowdNavEnv] = {}
"""A worker's env per dataset and config: built once per process, not once per round."""


def collect(
    data: DataSpec, config: HmpConfig, weights: dict[str, torch.Tensor] | None, tasks: Sequence[EpisodeTask]
) -> list[Trajectory]:
    """A worker's share of a round: the ORCA demonstrator (``weights`` None) or the ε-greedy network."""
    torch.set_num_threads(1)  # one core per worker: the workers are the parallelism
    key = (data, config)
    if key not in _ENVS:
        _ENVS[key] = CrowdNavEnv(data.open(), config)
    env = _ENVS[key]
    k = config.checkpoints.k
    value = None if weights is None else network_value(network_from(config.train.variant, weights, k))
    out = []
    for task in tasks:
        if value is None:
            policy: Any = OrcaRobot()
        else:
            rng = np.random.default_rng(task.seed)
            policy = ValuePolicy(value, config.train.gamma, task.epsilon, rng, config.train.exploration)
        recorder = Recorder()
        result = run_episode(env, policy, task.episode_id, task.seed, recorder)
        out.append(recorder.trajectory(task.index, result))
    return out


def collect_parallel(
    data: DataSpec,
    config: HmpConfig,
    weights: dict[str, torch.Tensor] | None,
    tasks: Sequence[EpisodeTask],
    backend: Backend,
    desc: str | None = None,
) -> list[Trajectory]:
    """Tasks spread over the backend's workers in small shares (so a bar named ``desc`` moves); the
    trajectories come back in task order, whoever ran them."""
    size = max(1, math.ceil(len(tasks) / (4 * backend.workers)))
    shares = [list(tasks[i : i + size]) for i in range(0, len(tasks), size)]
    runner = parallel(backend, len(shares))
    done: list[Trajectory] = []
    with tqdm(total=len(tasks), desc=desc, unit="episode", disable=desc is None, leave=False) as bar:
        for batch in runner((collect, (data, config, weights, s), {}) for s in shares):
            done += batch
            bar.update(len(batch))
    return sorted(done, key=lambda t: t.index)


# -- the network -----------------------------------------------------------------------------------------


def network_from(variant: str, weights: dict[str, torch.Tensor] | None = None, k: int = 2) -> ValueNetwork:
    """A variant's network for K checkpoint features (the run config's), in eval mode."""
    net = ValueNetwork(dataclasses.replace(preset(variant), checkpoint_k=k))
    if weights is not None:
        net.load_state_dict(weights)
    return net.eval()


def network_value(net: ValueNetwork) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """The look-ahead's value function: the 81 candidates through the folded inference network, in float32.

    Not bf16: one step's candidates differ in value by ~0.004 (a 0.75 m step of a ~2.5 value), below bf16's
    resolution at that size, and bf16 values picked another action than the network's in 35 % of steps of
    an ORCA-driven episode (float32 folded: all of them the same)."""
    fast = fold_for_inference(net, torch.float32)
    return lambda robot, entities: candidate_values(fast, robot, entities)


def tensors(*arrays: np.ndarray) -> list[torch.Tensor]:
    return [torch.from_numpy(np.ascontiguousarray(a)) for a in arrays]


def td_targets(target: ValueNetwork, batch: Batch, discount: float) -> torch.Tensor:
    """r_t + γ^(Δt·v_pref)·V̂(s_(t+1)), and r_t alone where the step ended the episode (not a timeout)."""
    robot, entities, mask, reward, done = tensors(
        batch.next_robot, batch.next_entities, batch.next_mask, batch.reward, batch.done
    )
    with torch.no_grad():
        future = target(robot, entities, mask)
    return reward + discount * torch.where(done, torch.zeros_like(future), future)


def sgd_step(
    net: ValueNetwork, optimiser: torch.optim.Optimizer, robot, entities, mask, targets: torch.Tensor
) -> float:
    """One mean-squared-error step of V toward ``targets``."""
    net.train()
    loss = torch.nn.functional.mse_loss(net(robot, entities, mask), targets)
    optimiser.zero_grad()
    loss.backward()
    optimiser.step()
    return float(loss.detach())


# -- the run directory -----------------------------------------------------------------------------------


def dataset_hash(dataset: Dataset) -> str:
    """One hash of the dataset's manifests (which hold every shard's sha256)."""
    manifests = sorted(json.dumps(m, sort_keys=True) for m in dataset.manifests)
    return hashlib.sha256("\n".join(manifests).encode()).hexdigest()


RESUMABLE_CHANGES = ("rl_episodes", "workers")
"""Settings a resumed run may change: a longer run, another machine."""


def claim_run(out: Path, config: HmpConfig, dataset: Dataset) -> None:
    """Record the config and dataset of a new run, or check that a resumed run has the same ones."""
    settings = config.as_json()
    digest = {"manifest_sha256": dataset_hash(dataset), "shards": [str(d) for d in dataset.shard_dirs]}
    config_file, dataset_file = out / "config.json", out / "dataset.json"
    if config_file.exists():
        held = with_defaults(json.loads(config_file.read_text()), HmpConfig().as_json())
        free = {k: settings["train"][k] for k in RESUMABLE_CHANGES}
        if {**held, "train": {**held["train"], **free}} != settings:
            raise TrainError(
                f"{out} is a run of another config; train it with {config_file} or use a new --out"
            )
        if json.loads(dataset_file.read_text())["manifest_sha256"] != digest["manifest_sha256"]:
            raise TrainError(
                f"{out} was trained on another dataset (manifest hash in {dataset_file}); refusing"
            )
    write_json(config_file, settings)  # rl_episodes may have grown: the run goes on
    if not dataset_file.exists():
        write_json(dataset_file, digest)


def save_model(path: Path, net: ValueNetwork, config: HmpConfig) -> None:
    """What a policy needs: the variant, γ and the weights."""
    buffer = io.BytesIO()
    torch.save(
        {"variant": config.train.variant, "gamma": config.train.gamma, "weights": net.state_dict()}, buffer
    )
    write_bytes(path, buffer.getvalue())


def load_value_function(path: Path) -> tuple[Callable[[np.ndarray, np.ndarray], np.ndarray], float]:
    """A saved model's value function for the look-ahead, and its γ."""
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError) as exc:
        raise TrainError(f"{path}: not a model written by hmp train ({exc})") from exc
    net = network_from(
        saved["variant"], saved["weights"], saved.get("checkpoint_k", 2)
    )  # K = 2 before it was saved
    return network_value(net), float(saved["gamma"])


LOG_FIELDS = ("phase", "episodes", "epsilon", "loss", "SR", "CR", "timeout", "reward", "seconds")
VALIDATION_FIELDS = ("phase", "episodes", "val_episodes", *TABLE_ROWS)


def write_csv(path: Path, fields: Sequence[str], rows: Sequence[dict[str, Any]]) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(fields), extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_bytes(path, buffer.getvalue().encode())


# -- the run ---------------------------------------------------------------------------------------------


class Run:
    """A training run's state: what a checkpoint holds, and the steps of Algorithm 1 over it."""

    def __init__(self, out: Path, data: DataSpec, config: HmpConfig, backend: Backend, progress: bool):
        self.out, self.data, self.config, self.backend, self.progress = out, data, config, backend, progress
        self.train_cfg = config.train
        self.discount = step_discount(self.train_cfg.gamma, config.crowd.dt_s, config.robot.v_pref_m_s)
        self.dataset = data.open()
        self.train_ids = self.dataset.episode_ids("train")
        if not self.train_ids:
            raise TrainError("the dataset's train split has no episodes")
        torch.manual_seed(self.train_cfg.seed)
        self.net = network_from(self.train_cfg.variant, k=config.checkpoints.k).train()
        self.target = network_from(self.train_cfg.variant, k=config.checkpoints.k)
        self.target.load_state_dict(self.net.state_dict())
        self.optimiser = self._optimiser(self.train_cfg.il_lr)
        self.rng = np.random.default_rng([self.train_cfg.seed, 2])
        self.phase = "il"
        self.il_epochs_done = 0
        self.episodes = 0
        """V-learning episodes done."""
        self.best_ws = -np.inf
        self.log: list[dict[str, Any]] = []
        self.validations: list[dict[str, Any]] = []
        self.memory: ReplayMemory | None = None

    def _optimiser(self, lr: float) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.net.parameters(), lr=lr, momentum=self.train_cfg.momentum)

    # -- checkpoints -----------------------------------------------------------------------------------

    @property
    def state_file(self) -> Path:
        return self.out / "checkpoints" / "state.pt"

    def save(self) -> None:
        """Replay first, then the state naming it: a kill in between leaves the previous pair intact."""
        replay = None
        if self.memory is not None:
            replay = f"replay-{self.phase}-{self.il_epochs_done}-{self.episodes}.npz"
            self.memory.save(self.out / "checkpoints" / replay)
        state = {
            "phase": self.phase,
            "il_epochs_done": self.il_epochs_done,
            "episodes": self.episodes,
            "best_ws": self.best_ws,
            "net": self.net.state_dict(),
            "target": self.target.state_dict(),
            "optimiser": self.optimiser.state_dict(),
            "rng": self.rng.bit_generator.state,
            "log": self.log,
            "validations": self.validations,
            "replay": replay,
        }
        buffer = io.BytesIO()
        torch.save(state, buffer)
        write_bytes(self.state_file, buffer.getvalue())
        for old in (self.out / "checkpoints").glob("replay-*.npz"):
            if old.name != replay:
                old.unlink(missing_ok=True)

    def restore(self) -> bool:
        """Load the last checkpoint, if any."""
        if not self.state_file.exists():
            return False
        state = torch.load(self.state_file, map_location="cpu", weights_only=False)
        self.phase, self.il_epochs_done, self.episodes = (
            state["phase"],
            state["il_epochs_done"],
            state["episodes"],
        )
        self.best_ws, self.log, self.validations = state["best_ws"], state["log"], state["validations"]
        self.net.load_state_dict(state["net"])
        self.target.load_state_dict(state["target"])
        self.optimiser = self._optimiser(self.train_cfg.il_lr if self.phase == "il" else self.train_cfg.rl_lr)
        self.optimiser.load_state_dict(state["optimiser"])
        self.rng.bit_generator.state = state["rng"]
        if state["replay"] is not None:
            self.memory = ReplayMemory.load(self.out / "checkpoints" / state["replay"])
        return True

    # -- Algorithm 1 -----------------------------------------------------------------------------------

    def new_memory(self, sample: Trajectory) -> ReplayMemory:
        return ReplayMemory(
            self.train_cfg.replay_capacity,
            sample.robot.shape[1],
            sample.entities.shape[1],
            sample.entities.shape[2],
        )

    def imitation(self) -> None:
        """ORCA demonstrations, value targets from their discounted returns, ``il_epochs`` of SGD."""
        cfg = self.train_cfg
        started = time.perf_counter()
        examples = None if self.memory is None else demonstrations_in(self.memory, self.discount)
        if examples is None:
            tasks = episode_tasks(self.train_ids, cfg.seed, 0, 0, cfg.il_episodes, lambda _: 0.0)
            demos = self.collect(None, tasks, "demonstrations")
            if not demos:
                self.phase = "rl"
                return
            states = (np.concatenate([getattr(t, k) for t in demos]) for k in ("robot", "entities", "mask"))
            targets = np.concatenate([t.returns(self.discount) for t in demos]).astype(np.float32)
            examples = (*states, targets)
            if self.memory is None:  # the demonstrations seed the replay memory (once, even if resumed)
                self.memory = self.new_memory(demos[0])
                for t in demos:
                    t.push_to(self.memory)
            if self.il_epochs_done == 0:  # else the restored log has it
                self.log_round("il-demos", demos, np.nan, started)
        robot, entities, mask, targets = examples
        epochs = range(self.il_epochs_done, cfg.il_epochs)
        for epoch in tqdm(epochs, desc="imitation", unit="epoch", disable=not self.progress):
            started = time.perf_counter()
            order = self.rng.permutation(len(targets))
            losses = [
                sgd_step(
                    self.net, self.optimiser, *tensors(robot[rows], entities[rows], mask[rows], targets[rows])
                )
                for rows in np.array_split(order, max(1, len(order) // cfg.batch_size))
            ]
            self.il_epochs_done = epoch + 1
            self.log.append({"phase": "il", "episodes": 0, "epsilon": 0.0, "loss": float(np.mean(losses)),
                             "seconds": time.perf_counter() - started})  # fmt: skip
            if self.il_epochs_done % cfg.il_checkpoint_epochs == 0 and self.il_epochs_done < cfg.il_epochs:
                self.save()
        self.phase = "rl"
        self.target.load_state_dict(self.net.state_dict())
        self.optimiser = self._optimiser(cfg.rl_lr)
        self.validate("il")
        self.save()

    def v_learning(self) -> None:
        """Rounds of parallel episodes, replay and TD steps until ``rl_episodes``."""
        cfg = self.train_cfg
        bar = tqdm(total=cfg.rl_episodes, initial=self.episodes, desc="V-learning", unit="episode",
                   disable=not self.progress)  # fmt: skip
        while self.episodes < cfg.rl_episodes:
            started = time.perf_counter()
            count = min(cfg.episodes_per_round, cfg.rl_episodes - self.episodes)
            tasks = episode_tasks(self.train_ids, cfg.seed, 1, self.episodes, count, cfg.epsilon)
            trajectories = self.collect(self.net.state_dict(), tasks)
            if self.memory is None:
                self.memory = self.new_memory(trajectories[0])
            for t in trajectories:
                t.push_to(self.memory)
            losses = [self.td_step() for _ in range(cfg.train_batches)]
            before, self.episodes = self.episodes, self.episodes + count
            self.log_round("rl", trajectories, float(np.mean(losses)) if losses else np.nan, started,
                           float(np.mean([t.epsilon for t in tasks])))  # fmt: skip
            if crossed(before, self.episodes, cfg.target_update_episodes):
                self.target.load_state_dict(self.net.state_dict())
            if crossed(before, self.episodes, cfg.validation_interval):
                self.validate("rl")
            if crossed(before, self.episodes, cfg.checkpoint_interval) or self.episodes == cfg.rl_episodes:
                self.save()
            bar.update(count)
        bar.close()

    def td_step(self) -> float:
        assert self.memory is not None
        batch = self.memory.sample(self.rng, self.train_cfg.batch_size)
        targets = td_targets(self.target, batch, self.discount)
        return sgd_step(self.net, self.optimiser, *tensors(batch.robot, batch.entities, batch.mask), targets)

    def collect(
        self, weights: dict[str, torch.Tensor] | None, tasks: Sequence[EpisodeTask], desc: str | None = None
    ) -> list[Trajectory]:
        """Run ``tasks`` on the workers; ``desc`` names a progress bar (shown when the run shows its own)."""
        desc = desc if self.progress else None
        trajectories = collect_parallel(self.data, self.config, weights, tasks, self.backend, desc)
        torch.set_num_threads(self.backend.workers)  # a serial backend collected in this process, on one
        return trajectories

    # -- validation and logs ---------------------------------------------------------------------------

    def validate(self, phase: str) -> None:
        """The greedy policy on the val split; the best weighted score's weights become ``best.pt``."""
        cfg = self.train_cfg
        model = self.out / "checkpoints" / f"model-{phase}-{self.episodes:07d}.pt"
        save_model(model, self.net.eval(), self.config)
        if not self.dataset.episode_ids("val"):
            return
        results = evaluate(self.data, [PolicySpec(cfg.variant, model)], self.out / "validation" / model.stem,
                           self.config, split="val", episodes=cfg.validation_episodes, seed=cfg.seed,
                           backend=self.backend, progress=False)[cfg.variant]  # fmt: skip
        torch.set_num_threads(self.backend.workers)  # a one-chunk evaluation ran here, on one thread
        metrics = summarise(results).row()
        row = {**metrics, "phase": phase, "episodes": self.episodes, "val_episodes": metrics["episodes"]}
        self.validations.append(row)
        if row["WS"] > self.best_ws:
            self.best_ws = row["WS"]
            write_bytes(self.out / "best.pt", model.read_bytes())
        write_csv(self.out / "validation.csv", VALIDATION_FIELDS, self.validations)
        self.draw()

    def log_round(
        self,
        phase: str,
        trajectories: Sequence[Trajectory],
        loss: float,
        started: float,
        epsilon: float = 0.0,
    ) -> None:
        metrics = summarise(t.result for t in trajectories)
        self.log.append({"phase": phase, "episodes": self.episodes, "epsilon": epsilon, "loss": loss,
                         "SR": metrics.success.value, "CR": metrics.collision.value,
                         "timeout": metrics.timeout.value, "WS": metrics.weighted_score,
                         "reward": float(np.mean([t.reward.sum() for t in trajectories])),
                         "seconds": time.perf_counter() - started})  # fmt: skip
        write_csv(self.out / "train.csv", LOG_FIELDS, self.log)

    def draw(self) -> None:
        from hmp.evaluation.curves import draw_curves  # matplotlib only when a figure is drawn

        with atomic_path(self.out / "curves.png") as tmp:
            draw_curves(self.log, self.validations, tmp, self.train_cfg.variant)


def crossed(before: int, after: int, interval: int) -> bool:
    """Whether a multiple of ``interval`` lies in (before, after]."""
    return after // interval > before // interval


def train(
    data: DataSpec,
    config: HmpConfig,
    out: Path,
    backend: Backend | None = None,
    progress: bool = True,
) -> Run:
    """Algorithm 1 into ``out``: imitation, then V-learning, validating and checkpointing; resumes ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    backend = backend or Backend(jobs=config.train.workers or os.cpu_count() or 1)
    run = Run(out, data, config, backend, progress)
    claim_run(out, config, run.dataset)
    resumed = run.restore()
    torch.set_num_threads(backend.workers)  # the main process optimises while the workers wait
    # With several threads, the backward pass of the packed (masked) entity rows accumulates in a varying
    # order unless told not to; determinism is what makes a resumed run equal an uninterrupted one.
    was_deterministic = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        with session(backend):
            if not resumed:
                run.validate("init")  # the untrained network: the floor the curves start from
            if run.phase == "il":
                run.imitation()
            run.v_learning()
    finally:
        torch.use_deterministic_algorithms(was_deterministic)
    save_model(out / "final.pt", run.net.eval(), config)
    run.draw()
    return run
