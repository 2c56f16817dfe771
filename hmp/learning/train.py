"""Algorithm 1: imitation learning from ORCA, then deep V-learning with parallel episodes, replay and a
target network, validating on the val split and keeping the best weights by weighted score.

Read top to bottom, :class:`Run` is the algorithm; a run killed and started again continues exactly as if
it had never stopped (``docs/learning.md`` says how). Collection is :mod:`.collect`, the run folder
:mod:`.runs`.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from hmp.data import DataSpec
from hmp.errors import TrainError
from hmp.evaluation.evaluate import evaluate
from hmp.evaluation.metrics import summarise
from hmp.learning.choices import ChoiceBatch, Choices
from hmp.learning.collect import (
    EpisodePool,
    EpisodeTask,
    Trajectory,
    collect_parallel,
    demonstrations_in,
    episode_tasks,
)
from hmp.learning.config import HmpConfig
from hmp.learning.device import CPU, cpu_weights, resolve_device
from hmp.learning.model import ValueNetwork, network_from, standardise_inputs
from hmp.learning.replay import Batch, ReplayMemory
from hmp.learning.run_log import RunLog
from hmp.learning.runs import (
    claim_run,
    dataset_record,
    load_checkpoint,
    model_file,
    save_checkpoint,
)
from hmp.learning.saved import TrainedPolicy, save_model
from hmp.learning.threads import episode_thread, fix_threads, on_episode_thread
from pipeline.base.atomic import exclusive, write_bytes
from pipeline.base.backends import Backend, session

# -- the TD maths ----------------------------------------------------------------------------------------


def tensors(*arrays: np.ndarray, device: torch.device = CPU) -> list[torch.Tensor]:
    return [torch.from_numpy(np.ascontiguousarray(a)).to(device) for a in arrays]


def device_of(net: torch.nn.Module) -> torch.device:
    return next(net.parameters()).device


def td_targets(target: ValueNetwork, batch: Batch) -> torch.Tensor:
    """The batch's discounted rewards + γ^k·V̂(s_(t+k)), the rewards alone where the episode ended within
    them (not a timeout): r_t + γ^(Δt·v_pref)·V̂(s_(t+1)) for one-step samples."""
    robot, entities, mask, reward, done, discount = tensors(
        batch.next_robot, batch.next_entities, batch.next_mask, batch.reward, batch.done, batch.next_discount,
        device=device_of(target),
    )  # fmt: skip
    with torch.no_grad():
        future = target(robot, entities, mask)
    return reward + discount * torch.where(done, torch.zeros_like(future), future)


@dataclass(frozen=True)
class Ranking:
    """The ranking loss (imitation's, and V-learning's with rl_rank_weight): a sampled batch of the
    teacher's choices and how to score them."""

    batch: ChoiceBatch
    discount: float
    temperature: float
    weight: float

    def rows(self, device: torch.device) -> list[torch.Tensor]:
        """Robot, entities and mask of the candidates whose step does not end the episode: the only ones
        with a value to compute (an ended step's score is its reward alone)."""
        live = ~self.batch.done.reshape(-1)
        return tensors(
            self.batch.robot[live], self.batch.entities[live], self.batch.mask[live], device=device
        )

    def loss(self, values: torch.Tensor) -> torch.Tensor:
        """Cross-entropy of the teacher's candidate (first of each state's) under the softmax of the
        look-ahead scores R + γ^(Δt·v_pref)·V (R alone where the step ends the episode), over ``values``
        of the batch's :meth:`rows`."""
        reward, done = tensors(self.batch.reward, self.batch.done, device=values.device)
        future = torch.zeros_like(reward).masked_scatter(~done, values.to(reward.dtype))
        scores = (reward + self.discount * future) / self.temperature
        teacher = torch.zeros(len(scores), dtype=torch.long, device=values.device)
        return self.weight * torch.nn.functional.cross_entropy(scores, teacher)


def sgd_step(
    net: ValueNetwork,
    optimiser: torch.optim.Optimizer,
    robot: torch.Tensor,
    entities: torch.Tensor,
    mask: torch.Tensor,
    targets: torch.Tensor,
    ranking: Ranking | None = None,
    clip_norm: float = 0.0,
) -> tuple[float, float]:
    """One mean-squared-error step of V toward ``targets``, plus the ranking loss if given (one forward
    pass over both, so that batch norm sees them in one batch), the gradient's norm clipped to
    ``clip_norm`` if positive. Returns the two losses (the ranking's NaN without it)."""
    net.train()
    if ranking is not None:
        ranked = ranking.rows(robot.device)
        robot, entities, mask = (
            torch.cat(pair) for pair in zip((robot, entities, mask), ranked, strict=True)
        )
    values = net(robot, entities, mask)
    value_loss = torch.nn.functional.mse_loss(values[: len(targets)], targets)
    rank_loss = ranking.loss(values[len(targets) :]) if ranking is not None else None
    optimiser.zero_grad()
    (value_loss if rank_loss is None else value_loss + rank_loss).backward()
    if clip_norm > 0:
        torch.nn.utils.clip_grad_norm_(net.parameters(), clip_norm)
    optimiser.step()
    return float(value_loss.detach()), math.nan if rank_loss is None else float(rank_loss.detach())


def crossed(before: int, after: int, interval: int) -> bool:
    """Whether a multiple of ``interval`` lies in (before, after]."""
    return after // interval > before // interval


# -- the run ---------------------------------------------------------------------------------------------


class Run:
    """Algorithm 1 over one run folder: the learner's state (networks, optimiser, replay, stored choices,
    counters) and the steps that change it, imitation, DAgger, V-learning and validation; what a checkpoint
    holds and takes up again. Collection is :mod:`hmp.learning.collect`'s, the records :class:`RunLog`'s."""

    def __init__(self, out: Path, data: DataSpec, config: HmpConfig, backend: Backend, progress: bool):
        self.out, self.data, self.config, self.backend, self.progress = out, data, config, backend, progress
        self.train_cfg = config.train
        self.discount = config.discount(self.train_cfg.gamma).per_step
        self.dataset = data.open()
        train_ids = self.dataset.episode_ids("train")
        if not train_ids:
            raise TrainError("the dataset's train split has no episodes")
        self.train_pool = EpisodePool.by_city(train_ids, self.train_cfg.city_weighting)
        torch.manual_seed(self.train_cfg.seed)
        variant, k, norm = self.train_cfg.variant, config.checkpoints.k, self.train_cfg.batch_norm
        # Initialised on the CPU, whatever the device, so that a seed gives the same weights everywhere.
        self.device = resolve_device(self.train_cfg.device)
        self.net = network_from(variant, k=k, batch_norm=norm).train().to(self.device)
        self.target = network_from(variant, k=k, batch_norm=norm).to(self.device)
        self.target.load_state_dict(self.net.state_dict())
        self.optimiser = self._optimiser(self.train_cfg.il_lr)
        self.rng = np.random.default_rng([self.train_cfg.seed, 2])
        self.phase = "il"
        self.il_epochs_done = 0
        self.episodes = 0
        """V-learning episodes done."""
        self.best_ws = -np.inf
        self.log = RunLog(out, self.train_cfg.variant)
        self.memory: ReplayMemory | None = None
        self.choices: Choices | None = None
        """The teacher's stored choices, for the ranking loss of imitation."""
        self.dagger_done = 0
        """DAgger rounds collected."""

    def _optimiser(self, lr: float) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.net.parameters(), lr=lr, momentum=self.train_cfg.momentum)

    # -- Algorithm 1 -----------------------------------------------------------------------------------

    def imitation(self) -> None:
        """ORCA demonstrations, value targets from their discounted returns, ``il_epochs`` of SGD; then the
        DAgger rounds, each followed by ``dagger_epochs`` more."""
        cfg = self.train_cfg
        examples = self.demonstrations()
        if examples is None:
            self.phase = "rl"
            return
        robot, entities, mask, _ = examples
        if cfg.standardise_inputs and self.il_epochs_done == 0:  # else the restored weights hold it
            standardise_inputs(self.net, robot, entities, mask)
        while True:
            self.fit(examples, cfg.il_epochs + self.dagger_done * cfg.dagger_epochs)
            if self.dagger_done == cfg.dagger_rounds:
                break
            self.aggregate()
        self.phase = "rl"
        self.target.load_state_dict(self.net.state_dict())
        self.optimiser = self._optimiser(cfg.rl_lr)
        self.validate("il")
        self.save()

    def demonstrations(self) -> tuple[np.ndarray, ...] | None:
        """The imitation examples (robot, entities, mask, discounted return): from the replay memory when
        resumed, else from new ORCA episodes, which also seed the memory and the stored choices."""
        cfg = self.train_cfg
        started = time.perf_counter()
        examples = None if self.memory is None else demonstrations_in(self.memory, self.discount)
        if examples is not None:
            return examples
        tasks = episode_tasks(self.train_pool, cfg.seed, 0, 0, cfg.il_episodes, lambda _: 0.0)
        demos = self.collect(None, tasks, "demonstrations", self.label_stride)
        if not demos:
            return None
        states = (np.concatenate([getattr(t, k) for t in demos]) for k in ("robot", "entities", "mask"))
        returns = [t.returns(self.discount) for t in demos]
        targets = np.concatenate(returns).astype(np.float32)
        if self.memory is None:  # the demonstrations seed the replay memory (once, even if resumed)
            self.memory = demos[0].new_memory(cfg.replay_capacity)
            for t, value in zip(
                demos, returns, strict=True
            ):  # each step with its return: Algorithm 1's E ← D
                t.push_to(self.memory, cfg.timeout_terminal, value)
        if self.choices is None and self.label_stride:
            self.choices = Choices.concatenate([t.choices for t in demos if t.choices is not None])
        if self.il_epochs_done == 0:  # else the restored log has it
            self.log.round("il-demos", self.episodes, demos, [], started)
        return (*states, targets)

    @property
    def label_stride(self) -> int:
        """How often collection stores the teacher's choice: only when the ranking loss will use it."""
        return self.train_cfg.rank_stride if self.train_cfg.rank_weight > 0 else 0

    def fit(self, examples: tuple[np.ndarray, ...], until: int) -> None:
        """Imitation epochs up to ``until`` in all: the values, and the ranking of the stored choices."""
        cfg = self.train_cfg
        robot, entities, mask, targets = examples
        total = cfg.il_epochs + cfg.dagger_rounds * cfg.dagger_epochs
        epochs = range(self.il_epochs_done, until)
        for epoch in tqdm(epochs, desc="imitation", unit="epoch", disable=not self.progress):
            started = time.perf_counter()
            order = self.rng.permutation(len(targets))
            losses = []
            for rows in np.array_split(order, max(1, len(order) // cfg.batch_size)):
                r, e, m, t = tensors(
                    robot[rows], entities[rows], mask[rows], targets[rows], device=self.device
                )
                losses.append(sgd_step(self.net, self.optimiser, r, e, m, t, self.ranking(), cfg.clip_norm))
            self.il_epochs_done = epoch + 1
            value_loss, rank_loss = np.mean(losses, axis=0)
            self.log.epoch(value_loss, rank_loss, started)
            if self.il_epochs_done % cfg.il_checkpoint_epochs == 0 and self.il_epochs_done < total:
                self.save()

    def ranking(self, weight: float | None = None, states: int = 0) -> Ranking | None:
        """A batch of the ranking loss at ``weight`` over ``states`` stored choices (imitation's
        ``rank_weight`` and ``rank_states`` by default); None without choices or at weight 0."""
        cfg = self.train_cfg
        weight = cfg.rank_weight if weight is None else weight
        if self.choices is None or not len(self.choices) or weight == 0:
            return None
        radius = self.config.robot.radius_m
        batch = self.choices.sample(self.rng, states or cfg.rank_states, cfg.rank_candidates, radius)
        return Ranking(batch, self.discount, cfg.rank_temperature, weight)

    def aggregate(self) -> None:
        """One DAgger round: the imitated network drives greedily, the ORCA robot labels the states it
        reaches, and their choices join the stored ones."""
        cfg = self.train_cfg
        start = self.dagger_done * cfg.dagger_episodes
        self.label_greedy(2, start, cfg.dagger_episodes, f"DAgger {self.dagger_done + 1}", "dagger")
        self.dagger_done += 1
        self.save()

    def label_greedy(self, stream: int, start: int, count: int, desc: str, phase: str) -> None:
        """Tasks ``start .. start + count − 1`` of ``stream`` driven greedily by the network as it is, the
        ORCA robot's choices at the states it reaches joining the stored ones; logged as ``phase``."""
        started = time.perf_counter()
        tasks = episode_tasks(self.train_pool, self.train_cfg.seed, stream, start, count, lambda _: 0.0)
        runs = self.collect(self.weights(), tasks, desc, self.train_cfg.rank_stride)
        parts = [t.choices for t in runs if t.choices is not None]
        self.choices = Choices.concatenate([self.choices, *parts] if self.choices is not None else parts)
        self.log.round(phase, self.episodes, runs, [], started)

    def v_learning(self) -> None:
        """Rounds of parallel episodes, replay and TD steps until ``rl_episodes``."""
        cfg = self.train_cfg
        bar = tqdm(total=cfg.rl_episodes, initial=self.episodes, desc="V-learning", unit="episode",
                   disable=not self.progress)  # fmt: skip
        fix_threads(self.learner_threads())
        overlap = self.overlapped
        while self.episodes < cfg.rl_episodes:
            started = time.perf_counter()
            count = min(cfg.episodes_per_round, cfg.rl_episodes - self.episodes)
            tasks = episode_tasks(self.train_pool, cfg.seed, 1, self.episodes, count, cfg.epsilon)
            if overlap:  # this round's episodes collected while the learner runs the last round's steps
                with episode_thread() as pool:
                    # A copy: the steps below change the weights in place while the jobs are sent.
                    weights = {name: tensor.clone() for name, tensor in self.weights().items()}
                    collecting = pool.submit(collect_parallel, self.data, self.config, weights, tasks,
                                             self.backend)  # fmt: skip
                    losses = [self.td_step() for _ in range(cfg.train_batches)] if self.memory else []
                    trajectories = collecting.result()
            else:
                trajectories = self.collect(self.weights(), tasks)
            if self.memory is None:
                self.memory = trajectories[0].new_memory(cfg.replay_capacity)
            for t in trajectories:
                stored = self.stored_targets(t) if cfg.rl_targets == "stored" else None
                t.push_to(self.memory, cfg.timeout_terminal, stored)
            if not overlap:
                losses = [self.td_step() for _ in range(cfg.train_batches)]
            before, self.episodes = self.episodes, self.episodes + count
            epsilon = float(np.mean([t.epsilon for t in tasks]))
            self.log.round("rl", self.episodes, trajectories, losses, started, epsilon)
            if crossed(before, self.episodes, cfg.target_update_episodes):
                self.target.load_state_dict(self.net.state_dict())
            if cfg.rl_dagger_interval and crossed(before, self.episodes, cfg.rl_dagger_interval):
                earlier = self.episodes // cfg.rl_dagger_interval - 1  # rounds before this one
                start, count = earlier * cfg.rl_dagger_episodes, cfg.rl_dagger_episodes
                self.label_greedy(3, start, count, f"V-learning DAgger {earlier + 1}", "rl-dagger")
            if crossed(before, self.episodes, cfg.validation_interval):
                self.validate("rl")
            if crossed(before, self.episodes, cfg.checkpoint_interval) or self.episodes == cfg.rl_episodes:
                self.save()
            bar.update(count)
        bar.close()

    @property
    def overlapped(self) -> bool:
        """Whether V-learning collects while it learns (``collect_while_learning``, with workers to do it)."""
        return self.train_cfg.collect_while_learning and self.backend.workers > 1

    def learner_threads(self) -> int:
        """The torch threads this process optimises on in the phase it is in: one per worker, since the
        workers wait while it learns, or one beside them where V-learning collects while it learns. Fixed
        where a phase starts, resumed or not, so that a resumed run is the same."""
        return 1 if self.phase == "rl" and self.overlapped else self.backend.workers

    def td_step(self) -> tuple[float, float]:
        """One SGD step on a replay batch toward the target network's TD targets, with the ranking loss
        on the stored choices at ``rl_rank_weight`` (DQfD keeps its demonstrations' margin loss so)."""
        assert self.memory is not None
        cfg = self.train_cfg
        batch = self.memory.sample(self.rng, cfg.batch_size, self.discount, cfg.rl_return_steps)
        if cfg.rl_targets == "stored":
            if np.isnan(batch.value).any():  # only a memory from before targets were stored
                raise TrainError("stored TD targets asked for, but the replay memory holds rows without one")
            targets = torch.from_numpy(batch.value).to(self.device)
        else:
            targets = td_targets(self.target, batch)
        robot, entities, mask = tensors(batch.robot, batch.entities, batch.mask, device=self.device)
        ranking = self.ranking(cfg.rl_rank_weight, cfg.rl_rank_states)
        return sgd_step(self.net, self.optimiser, robot, entities, mask, targets, ranking, cfg.clip_norm)

    def stored_targets(self, t: Trajectory) -> np.ndarray:
        """Algorithm 2's ``value_t = r_t + γ·V̂(s_(t+1))`` for every step of ``t``, from the target network as
        it is now (the last step's reward alone where it ended the episode)."""
        after = [
            np.concatenate([steps[1:], last[None]])
            for steps, last in zip((t.robot, t.entities, t.mask), t.final, strict=True)
        ]
        with torch.no_grad():
            future = self.target(*tensors(*after, device=self.device)).double().cpu().numpy()
        if t.terminated(self.train_cfg.timeout_terminal):
            future[-1] = 0.0
        return (t.reward + self.discount * future).astype(np.float32)

    def weights(self) -> dict[str, torch.Tensor]:
        """The network's weights as the collection workers take them: on the CPU, whatever the device."""
        return cpu_weights(self.net)

    def collect(
        self,
        weights: dict[str, torch.Tensor] | None,
        tasks: Sequence[EpisodeTask],
        desc: str | None = None,
        label_stride: int = 0,
    ) -> list[Trajectory]:
        """Run ``tasks`` on the workers; ``desc`` names a progress bar (shown when the run shows its own);
        ``label_stride``: as :func:`~hmp.learning.collect.collect`."""
        desc = desc if self.progress else None
        return on_episode_thread(
            collect_parallel, self.data, self.config, weights, tasks, self.backend, desc, label_stride
        )

    # -- validation, logs and checkpoints ----------------------------------------------------------------

    def validate(self, phase: str) -> None:
        """The greedy policy on the val split; the best weighted score's weights become ``best.pt``. The
        untrained network's (``init``) is the curves' floor, never a candidate: a trained network whose WS
        is below 0 (more collisions than successes) is still kept over no training at all."""
        cfg = self.train_cfg
        model = model_file(self.out, phase, self.episodes)
        save_model(model, self.net.eval(), self.config, dataset_record(self.dataset))
        if not self.dataset.episode_ids("val"):
            return
        policy = TrainedPolicy(cfg.variant, model, cfg.device)
        folder = self.out / "validation" / model.stem
        results = on_episode_thread(evaluate, self.data, [policy], folder, self.config, split="val",
                                    seed=cfg.seed, episodes=cfg.validation_episodes, backend=self.backend,
                                    progress=False, lanes=cfg.envs_per_worker)  # fmt: skip
        metrics = summarise(results[cfg.variant]).row()
        row: dict[str, Any] = {**metrics, "phase": phase, "episodes": self.episodes,
                               "val_episodes": metrics["episodes"]}  # fmt: skip
        if phase != "init" and row["WS"] > self.best_ws:
            self.best_ws = row["WS"]
            write_bytes(self.out / "best.pt", model.read_bytes())
        self.log.validation(row)

    def save(self) -> None:
        """Everything a resumed run needs: weights, optimiser, target, replay, generator, counters, logs."""
        state = {
            "phase": self.phase,
            "il_epochs_done": self.il_epochs_done,
            "dagger_done": self.dagger_done,
            "episodes": self.episodes,
            "best_ws": self.best_ws,
            "net": self.net.state_dict(),
            "target": self.target.state_dict(),
            "optimiser": self.optimiser.state_dict(),
            "rng": self.rng.bit_generator.state,
            "log": self.log.rounds,
            "validations": self.log.validations,
        }
        tag = f"{self.phase}-{self.il_epochs_done}-{self.dagger_done}-{self.episodes}"
        save_checkpoint(self.out / "checkpoints", state, self.memory, tag, self.choices)

    def restore(self, saved: tuple[dict[str, Any], ReplayMemory | None, Choices | None]) -> None:
        """Take up a checkpoint (:func:`~hmp.learning.runs.load_checkpoint`'s)."""
        state, self.memory, self.choices = saved
        self.dagger_done = state.get("dagger_done", 0)  # none in a checkpoint from before DAgger
        self.phase, self.il_epochs_done, self.episodes = (
            state["phase"],
            state["il_epochs_done"],
            state["episodes"],
        )
        self.best_ws, self.log.rounds, self.log.validations = (
            state["best_ws"],
            state["log"],
            state["validations"],
        )
        self.net.load_state_dict(state["net"])
        self.target.load_state_dict(state["target"])
        lr = self.train_cfg.il_lr if self.phase == "il" else self.train_cfg.rl_lr
        self.optimiser = self._optimiser(lr)
        self.optimiser.load_state_dict(state["optimiser"])
        for group in self.optimiser.param_groups:  # the checkpoint's, unless rl_lr changed before V-learning
            group["lr"] = lr
        self.rng.bit_generator.state = state["rng"]


def train(
    data: DataSpec,
    config: HmpConfig,
    out: Path,
    backend: Backend | None = None,
    progress: bool = True,
) -> Run:
    """Algorithm 1 into ``out``: imitation, then V-learning, validating and checkpointing; resumes ``out``."""
    backend = backend or Backend(jobs=config.train.workers or os.cpu_count() or 1)
    run = Run(out, data, config, backend, progress)
    # The folder only now that the dataset was accepted (a refusal leaves none), one writer at a time.
    with exclusive(out, "hmp train"):
        return resumed(run, out, backend)


def resumed(run: Run, out: Path, backend: Backend) -> Run:
    """Algorithm 1 in ``run``'s folder from where its checkpoint left it (the folder's lock held)."""
    config = run.config
    saved = load_checkpoint(out / "checkpoints")
    claim_run(out, config, run.dataset, v_learning_started=saved is not None and saved[0]["episodes"] > 0)
    if saved is not None:
        run.restore(saved)
    fix_threads(run.learner_threads())
    # With several threads, the backward pass of the packed (masked) entity rows accumulates in a varying
    # order unless told not to; determinism is what makes a resumed run equal an uninterrupted one.
    was_deterministic = torch.are_deterministic_algorithms_enabled()
    # CUDA has no deterministic kernels for some ops: there a run warns instead (bit-for-bit is the CPU's).
    torch.use_deterministic_algorithms(True, warn_only=run.device.type != "cpu")
    try:
        with session(backend):
            if saved is None:
                run.validate("init")  # the untrained network: the floor the curves start from
            if run.phase == "il":
                run.imitation()
            run.v_learning()
    finally:
        torch.use_deterministic_algorithms(was_deterministic)
    save_model(out / "final.pt", run.net.eval(), config, dataset_record(run.dataset))
    run.log.draw()
    return run
