"""One V-learning round of the shipped protocol, profiled, and V-learning episodes per hour.

Runs the shipped protocol's V-learning (``configs/protocol.toml``: 8 episodes a round, 50
SGD steps of 100 replay scenes with the ranking loss of 48 stored choices × 16 candidates) from the shipped
HMP-DRL's weights (``reports/models/hmp-drl.pt``: a trained network's episodes last as long as training's
do; an untrained one's end in a few dozen steps), its replay memory and stored choices seeded by ORCA
demonstrations, on ``--workers`` loky workers as ``hmp train`` runs them. It prints:

- **the round's wall time split**: collection (the workers' episodes), SGD (replay sampling, TD targets,
  the ranking batch, forward + backward + update), checkpoints, and one validation of the protocol's 60
  episodes, with the share of the machine's cores busy in each (CPU seconds of this process and its
  workers ÷ wall seconds × cores: the rest is idle);
- **inside collection** (one worker's episodes run in this process, timed per call): the network's values
  of the 81 candidates, the look-ahead, the env step (the crowd's ORCA step, spawning, routing and the
  reward inside it), and the rest;
- **inside SGD**: the step with and without the ranking loss, alternately on copies of the same network;
- **V-learning episodes per hour** of each ``--modes`` (``before``: the code's reference paths, ``after``:
  the faster ones), rounds alternating between modes so that the machine's drift falls on each alike, with
  a validation every 200 episodes and a checkpoint every 64 as the protocol has them, and the ratio.

Usage: ``.venv/bin/python bench/round.py [--rounds 6] [--workers 2]`` after ``make dataset CITY=helsinki``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import tempfile
import time
import tomllib
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import numpy as np
import psutil
import torch

import hmp.evaluation.evaluate as evaluating
import hmp.learning.collect as collecting
import hmp.learning.train as training
from hmp.data import DataSpec
from hmp.evaluation.evaluate import evaluate
from hmp.learning.collect import EpisodePool, collect, episode_tasks
from hmp.learning.config import HmpConfig, load_config
from hmp.learning.inference import FastValue
from hmp.learning.model import ValueNetwork, per_row_values
from hmp.learning.onnx_values import OnnxValue
from hmp.learning.policy import ValuePolicy
from hmp.learning.saved import TrainedPolicy, load_model, save_model
from hmp.learning.threads import fix_threads
from hmp.sim.crowd import Crowd
from hmp.sim.env import CrowdNavEnv
from pipeline.base.backends import Backend, session

PROTOCOL = "protocol"
AFTER = ["collect_while_learning=true"]
"""The after mode's settings beside the current code paths."""


class Clock:
    """Wall and CPU seconds (this process and its workers) per named part."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = defaultdict(float)
        self.cpu: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)

    @staticmethod
    def cpu_now() -> float:
        me = psutil.Process()
        total = sum(me.cpu_times()[:2])
        for child in me.children(recursive=True):
            with suppress(psutil.Error):  # a worker that ended meanwhile
                total += sum(child.cpu_times()[:2])
        return total

    @contextmanager
    def part(self, name: str, cpu: bool = True) -> Iterator[None]:
        wall, used = time.perf_counter(), self.cpu_now() if cpu else 0.0
        try:
            yield
        finally:
            self.wall[name] += time.perf_counter() - wall
            self.cpu[name] += (self.cpu_now() - used) if cpu else 0.0
            self.calls[name] += 1

    def wrap(self, name: str, function: Callable[..., Any], cpu: bool = True) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            with self.part(name, cpu):
                return function(*args, **kwargs)

        return timed


def with_train(config: HmpConfig, **changes: Any) -> HmpConfig:
    return dataclasses.replace(config, train=dataclasses.replace(config.train, **changes))


def seeded_run(data: DataSpec, config: HmpConfig, model: Path, out: Path, backend: Backend) -> training.Run:
    """A run in V-learning from the shipped weights, its memory and choices from ORCA demonstrations."""
    run = training.Run(out, data, config, backend, progress=False)
    net = load_model(model).net
    run.net.load_state_dict(net.state_dict())
    run.target.load_state_dict(net.state_dict())
    run.demonstrations()
    run.phase = "rl"
    run.optimiser = run._optimiser(config.train.rl_lr)
    return run


def inside_collection(data: DataSpec, config: HmpConfig, weights: dict, name: str, episodes: int) -> None:
    """One worker's share, in this process, with the parts of a policy step timed per call."""
    clock = Clock()
    patched = [
        (FastValue, "many", "network values (81 candidates)"),  # torch's, off the CPU
        (OnnxValue, "many", "network values (81 candidates)"),  # onnxruntime's, on the CPU
        (CrowdNavEnv, "lookahead", "look-ahead (81 next states, rewards)"),
        (CrowdNavEnv, "step", "env step (all of it)"),
        (Crowd, "step", "  of which the crowd's ORCA step"),
        (Crowd, "spawn", "  of which spawning and routing"),
        (CrowdNavEnv, "reset", "env reset (map statics, first crowd)"),
    ]
    originals = [(owner, attr, getattr(owner, attr)) for owner, attr, _ in patched]
    for owner, attr, part in patched:
        setattr(owner, attr, clock.wrap(part, getattr(owner, attr), cpu=False))
    try:
        pool = EpisodePool(data.open().episode_ids("train"))
        tasks = episode_tasks(pool, 7, 1, 0, episodes, config.train.epsilon)
        with clock.part("whole", cpu=False):
            trajectories = collect(data, config, weights, tasks)
    finally:
        for owner, attr, function in originals:
            setattr(owner, attr, function)
    whole = clock.wall.pop("whole")
    steps = sum(len(t.reward) for t in trajectories)
    print(f"{name}: inside collection: {episodes} episodes, {steps} env steps in {whole:.1f} s on one core "
          f"({1000 * whole / steps:.2f} ms a step):")  # fmt: skip
    for _, _, part in patched:
        seconds = clock.wall[part]
        print(f"  {part:<40}{1000 * seconds / steps:8.2f} ms a step {seconds / whole:7.1%}")
    top = sum(v for k, v in clock.wall.items() if not k.startswith("  "))
    print(f"  {'the rest (policy, observation, records)':<40}{1000 * (whole - top) / steps:8.2f} ms a step "
          f"{(whole - top) / whole:7.1%}")  # fmt: skip


def inside_sgd(run: training.Run, steps: int) -> tuple[float, float]:
    """Median ms of a V-learning SGD step with the ranking loss and without it, alternately, on copies."""
    net, cfg = copy.deepcopy(run.net), run.train_cfg
    optimiser = torch.optim.SGD(net.parameters(), lr=cfg.rl_lr, momentum=cfg.momentum)
    times: dict[bool, list[float]] = {True: [], False: []}
    assert run.memory is not None
    for _ in range(steps):
        for ranked in (True, False):
            start = time.perf_counter()
            batch = run.memory.sample(run.rng, cfg.batch_size, run.discount, cfg.rl_return_steps)
            targets = training.td_targets(run.target, batch)
            robot, entities, mask = training.tensors(batch.robot, batch.entities, batch.mask)
            ranking = run.ranking(cfg.rl_rank_weight, cfg.rl_rank_states) if ranked else None
            training.sgd_step(net, optimiser, robot, entities, mask, targets, ranking, cfg.clip_norm)
            times[ranked].append(1000 * (time.perf_counter() - start))
    return float(np.median(times[True])), float(np.median(times[False]))


def validation_seconds(run: training.Run, clock: Clock, episodes: int) -> float:
    """One validation as the protocol runs it (``episodes`` val episodes, the run's backend)."""
    model = run.out / "validation-model.pt"
    save_model(model, run.net.eval(), run.config)
    policy = TrainedPolicy(run.train_cfg.variant, model)
    with clock.part("validation"):
        evaluate(run.data, [policy], run.out / "validation", run.config, split="val", seed=0,
                 episodes=episodes, backend=run.backend, progress=False)  # fmt: skip
    return clock.wall["validation"]


MODES = ("before", "after")


def reference_scores(self: ValuePolicy, env: CrowdNavEnv) -> np.ndarray:
    """The look-ahead's scores before the speed-ups: every candidate valued, V dropped where a step ends."""
    look = env.lookahead()
    future = np.where(look.done, 0.0, self.value(look.robot, look.entities))
    return look.reward + self.discount.per_step * future


def reference_rows(self: training.Ranking, device: torch.device) -> list[torch.Tensor]:
    """Every ranked candidate, as before the speed-ups."""
    batch = self.batch
    return training.tensors(batch.robot, batch.entities, batch.mask, device=device)


def reference_loss(self: training.Ranking, values: torch.Tensor) -> torch.Tensor:
    reward, done = training.tensors(self.batch.reward, self.batch.done, device=values.device)
    future = torch.where(done, torch.zeros_like(reward), values.view(reward.shape))
    scores = (reward + self.discount * future) / self.temperature
    teacher = torch.zeros(len(scores), dtype=torch.long, device=values.device)
    return self.weight * torch.nn.functional.cross_entropy(scores, teacher)


CURRENT = {
    (ValuePolicy, "scores"): ValuePolicy.scores,
    (ValueNetwork, "forward"): ValueNetwork.forward,
    (training.Ranking, "rows"): training.Ranking.rows,
    (training.Ranking, "loss"): training.Ranking.loss,
}
REFERENCE = {
    (ValuePolicy, "scores"): reference_scores,
    (ValueNetwork, "forward"): per_row_values,
    (training.Ranking, "rows"): reference_rows,
    (training.Ranking, "loss"): reference_loss,
}


def use_mode(mode: str) -> None:
    """This process's code paths: the reference ones (``before``) or the current ones."""
    for (owner, name), function in (REFERENCE if mode == "before" else CURRENT).items():
        setattr(owner, name, function)


def in_mode(mode: str, function: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """A worker's job run with ``mode``'s code paths (workers outlive a round: every job sets its own)."""
    use_mode(mode)
    return function(*args, **kwargs)


@contextmanager
def mode(name: str) -> Iterator[None]:
    """``name``'s code paths here and in every collection and evaluation job sent to the workers."""
    use_mode(name)
    jobs = [(collecting, "collect"), (evaluating, "_run_and_label")]
    originals = [getattr(module, attr) for module, attr in jobs]
    for (module, attr), original in zip(jobs, originals, strict=True):
        setattr(module, attr, functools.partial(in_mode, name, original))
    try:
        yield
    finally:
        for (module, attr), original in zip(jobs, originals, strict=True):
            setattr(module, attr, original)
        use_mode("after")


def profile_round(run: training.Run, clock: Clock) -> None:
    """One V-learning round of ``run`` with its parts timed."""
    with_round = with_train(run.config, rl_episodes=run.episodes + run.train_cfg.episodes_per_round)
    run.config, run.train_cfg = with_round, with_round.train
    collect, save, td_step = run.collect, run.save, run.td_step
    run.collect = clock.wrap("collection", collect)  # type: ignore[method-assign]
    run.save = clock.wrap("checkpoint", save)  # type: ignore[method-assign]
    run.td_step = clock.wrap("SGD steps", td_step)  # type: ignore[method-assign]
    collecting_parallel = training.collect_parallel
    if run.overlapped:  # the round's collection runs in a thread beside the SGD steps
        training.collect_parallel = clock.wrap("collection", collecting_parallel)
    try:
        with clock.part("round"):
            run.v_learning()
    finally:
        run.collect, run.save, run.td_step = collect, save, td_step  # type: ignore[method-assign]
        training.collect_parallel = collecting_parallel


def settings(pairs: list[str]) -> dict[str, Any]:
    """``key=value`` pairs of ``[train]`` settings, the values as TOML reads them."""
    return tomllib.loads("\n".join(pairs))


def report(name: str, clock: Clock, rounds: int, cores: int, cfg: Any, protocol: Any) -> float:
    """Print a mode's round split; return its V-learning episodes per hour (validations included as
    ``protocol`` has them)."""
    per_round, round_s = cfg.episodes_per_round, clock.wall["round"] / rounds
    print(
        f"{name}: one V-learning round ({per_round} episodes, {cfg.train_batches} SGD steps), mean of "
        f"{rounds}: {round_s:.1f} s, cores busy {clock.cpu['round'] / clock.wall['round'] / cores:.1%}"
    )
    parts = ("collection", "SGD steps", "checkpoint")
    for part in parts:
        wall = clock.wall[part] / rounds
        busy = clock.cpu[part] / max(clock.wall[part], 1e-9) / cores
        print(f"  {part:<12}{wall:7.2f} s {wall / round_s:6.1%} of the round, cores busy {busy:6.1%}")
    validation = clock.wall["validation"]
    busy = clock.cpu["validation"] / validation / cores
    every = protocol.validation_interval / per_round * round_s
    share = validation / (validation + every)
    print(f"  validation ({cfg.validation_episodes} val episodes) {validation:.1f} s, cores busy {busy:.1%}: "
          f"{share:.1%} of V-learning at one per {protocol.validation_interval}")  # fmt: skip
    hour = 3600 * protocol.validation_interval / (every + validation)
    print(f"  V-learning episodes per hour: {hour:.0f}")
    return hour


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shards", type=Path, nargs="+", default=[Path("data/helsinki/shards")])
    parser.add_argument("--splits", type=Path, default=Path("data/helsinki/splits/splits.parquet"))
    parser.add_argument("--model", type=Path, default=Path("reports/models/hmp-drl.pt"))
    parser.add_argument("--rounds", type=int, default=6, help="rounds timed per mode, alternating")
    parser.add_argument("--workers", type=int, default=2, help="collection workers (the machine's cores)")
    parser.add_argument(
        "--demos", type=int, default=16, help="ORCA demonstrations seeding memory and choices"
    )
    parser.add_argument("--sgd-steps", type=int, default=20, help="SGD steps timed with and without ranking")
    parser.add_argument("--after", nargs="*", default=AFTER, metavar="KEY=VALUE",
                        help=f"[train] settings of the after mode (default: {' '.join(AFTER)})")  # fmt: skip
    args = parser.parse_args()
    data = DataSpec(tuple(args.shards), args.splits)
    protocol = load_config(PROTOCOL)
    seeding = {"il_episodes": args.demos, "validation_interval": 10**9}
    configs = {
        "before": with_train(protocol, **seeding),
        "after": with_train(protocol, **seeding, **settings(args.after)),
    }
    backend, cores = Backend(jobs=args.workers), args.workers
    clocks = {name: Clock() for name in MODES}
    with tempfile.TemporaryDirectory() as tmp, session(backend):
        runs = {}
        for name in MODES:
            with mode(name):
                inside_collection(
                    data, configs[name], load_model(args.model).net.state_dict(), name, args.demos // 2
                )
                runs[name] = seeded_run(data, configs[name], args.model, Path(tmp) / name, backend)
                profile_round(runs[name], Clock())  # warm-up: workers started, maps' statics built
        for _ in range(args.rounds):
            for name in MODES:
                with mode(name):
                    profile_round(runs[name], clocks[name])  # V-learning fixes the learner's threads
        for name in MODES:
            with mode(name):
                validation_seconds(runs[name], clocks[name], protocol.train.validation_episodes)
                fix_threads(args.workers)
                ranked, plain = inside_sgd(runs[name], args.sgd_steps)
                cfg = runs[name].train_cfg
                print(f"{name}: inside SGD ({args.workers} threads), median of {args.sgd_steps}: "
                      f"{ranked:.1f} ms with the ranking loss ({cfg.rl_rank_states or cfg.rank_states} x "
                      f"{cfg.rank_candidates} candidates), {plain:.1f} ms without: "
                      f"{ranked / plain:.2f}x")  # fmt: skip
    hours = {name: report(name, clocks[name], args.rounds, cores, configs[name].train, protocol.train)
             for name in MODES}  # fmt: skip
    print(
        f"after ({' '.join(args.after) or 'no settings changed'}) / before: "
        f"{hours['after'] / hours['before']:.2f}x V-learning episodes per hour"
    )


if __name__ == "__main__":
    main()
