"""Training speed: the policy step, collection with 1 and 2 workers, an SGD batch, and what the paper's
protocol would take here.

On the Helsinki dataset's 200 m maps (``make dataset CITY=helsinki`` first), with an untrained HMP-DRL
network (its speed does not depend on its weights):

- the whole policy step (81-candidate look-ahead, one forward pass of the folded float32 network the policy
  uses, env step) on one core, with the paper's crowd (12 per spawn) and twice it (24 per spawn), against
  the same step with the eval-mode network;
- the float32 floor of that step: the network's multiply-adds
  (:meth:`hmp.learning.inference.FastValue.multiply_adds`) at one core's matrix-product rate measured in
  the same process, and how many entity rows 3 ms fits;
- collection: env steps/s and episodes/hour through :func:`hmp.learning.collect.collect_parallel` with
  ``--workers`` workers (default 1 and 2; ε = 0.3, as mid-training), and with the fewest workers running
  ``--lanes`` N episodes each in lockstep (default 1, 4, 16, 64; :mod:`hmp.sim.lockstep`), per worker
  and against the first N, the same episodes for every N in alternating rounds (``--only-lockstep``
  measures this table alone);
- one SGD step (forward + backward) on a batch of 100 padded scenes, with the TD targets' forward pass,
  and the same step with the ranking loss of 16 stored choices × 16 candidates;
- from these, the projected wall time of ``configs/paper.toml`` (3 000 imitation episodes and their 200
  epochs, 60 000 V-learning episodes and their SGD rounds, 59 validations of 500 episodes) on this
  machine, at ``--episode-steps`` steps per episode (default 250: the ORCA robot's mean time to goal
  here, 63 s; a random network's episodes end in a few dozen steps, so the collection's own mean would
  flatter the projection).

``--device cuda`` (or ``auto``) puts the collection's values and the SGD step on the GPU.

Usage: ``.venv/bin/python bench/train.py [--episodes 8] [--device cuda --workers 1 16 --lanes 1 16 64]``
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import torch

from hmp.data import DataSpec
from hmp.learning.choices import Choices
from hmp.learning.collect import EpisodePool, collect_parallel, episode_tasks
from hmp.learning.config import DEVICES, HmpConfig, TrainConfig, load_config
from hmp.learning.device import resolve_device
from hmp.learning.inference import fold_for_inference, network_value
from hmp.learning.model import ValueNetwork, network_from
from hmp.learning.policy import ValuePolicy
from hmp.learning.replay import ReplayMemory
from hmp.learning.threads import fix_threads
from hmp.learning.train import Ranking, sgd_step, td_targets
from hmp.sim.crowd import CrowdConfig
from hmp.sim.env import CrowdNavEnv
from pipeline.base.backends import Backend


def crowd_of(per_type: int) -> HmpConfig:
    crowd = dataclasses.replace(
        CrowdConfig(), adults_per_spawn=per_type, bicycles_per_spawn=per_type, children_per_spawn=per_type
    )
    return HmpConfig(crowd=crowd)


def eager_value(net: torch.nn.Module):
    """The fp32 eval-mode network over the candidates: the reference the folded path is measured against."""

    def value(robot: np.ndarray, entities: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            r, e = torch.from_numpy(robot).float(), torch.from_numpy(entities).float()
            return net(r, e, torch.ones(e.shape[:2], dtype=torch.bool)).double().numpy()

    return value


def policy_step_ms(data: DataSpec, config: HmpConfig, value, steps: int) -> tuple[float, float]:
    """Median ms of act + step over ``steps`` steps, and the mean entity rows the network saw."""
    dataset = data.open()
    env = CrowdNavEnv(dataset, config)
    policy = ValuePolicy(value, config.discount(0.99), epsilon=0.0)
    ids = dataset.episode_ids()
    env.reset(seed=0, options={"episode": ids[3]})
    times, rows, episode = [], [], 0
    for _ in range(steps):
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(policy.act(env))
        times.append(1000 * (time.perf_counter() - start))
        rows.append(int(env._observe()["mask"].sum()))
        if terminated or truncated:
            episode += 1
            env.reset(seed=episode, options={"episode": ids[(3 + episode) % len(ids)]})
    return float(np.median(times)), float(np.mean(rows))


def with_train(config: HmpConfig, **changes: object) -> HmpConfig:
    return dataclasses.replace(config, train=dataclasses.replace(config.train, **changes))


def collection(
    data: DataSpec, workers: int, episodes: int, weights, lanes: int = 1, device: str = "cpu"
) -> tuple[float, float]:
    """Env steps/s and episodes/hour of ε-greedy collection, ``lanes`` episodes per worker in lockstep."""
    config = with_train(HmpConfig(), envs_per_worker=lanes, device=device)
    ids = data.open().episode_ids()
    tasks = episode_tasks(EpisodePool(ids), 0, 1, 0, episodes, lambda _: 0.3)
    backend = Backend(jobs=workers)
    # Start the workers and their envs on other episodes: an env keeps its last map's obstacles, so
    # warming on the measured ones would spare N = 64 (one env per episode) every map's building.
    warm = episode_tasks(EpisodePool(ids), 0, 1, episodes, workers * lanes, lambda _: 0.3)
    collect_parallel(data, config, weights, warm, backend)
    start = time.perf_counter()
    trajectories = collect_parallel(data, config, weights, tasks, backend)
    seconds = time.perf_counter() - start
    steps = sum(len(t.reward) for t in trajectories)
    return steps / seconds, episodes / seconds * 3600


def lockstep_table(
    data: DataSpec, workers: int, weights, lanes: list[int], episodes: int, rounds: int, device: str
) -> dict[int, float]:
    """Env steps/s per worker of the same ``episodes`` collected with each lockstep N, in ``rounds``
    alternating rounds (so that the machine's drifts fall on every N alike); prints the median rate and
    the median and range of each round's ratio to the first N. Returns the median ratios."""
    rates: dict[int, list[float]] = {n: [] for n in lanes}
    for _ in range(rounds):
        for n in lanes:
            rates[n].append(collection(data, workers, episodes, weights, n, device)[0] / workers)
    print(f"lockstep collection, {workers} worker(s) with N episodes each (hmp.sim.lockstep), the same "
          f"{episodes} episodes for every N, {rounds} alternating rounds:")  # fmt: skip
    gains = {}
    for n in lanes:
        ratios = np.array(rates[n]) / np.array(rates[lanes[0]])
        gains[n] = float(np.median(ratios))
        print(f"  N = {n:>3}: {np.median(rates[n]):7.0f} env steps/s per worker = {gains[n]:.2f}x N = "
              f"{lanes[0]} (rounds {ratios.min():.2f}-{ratios.max():.2f}x)")  # fmt: skip
    return gains


def sgd_batch_ms(data: DataSpec, device: torch.device, repeats: int = 30) -> tuple[float, float]:
    """Median ms of one TD step (targets from the target network, forward + backward + SGD update), and of
    the same step with the ranking loss of 16 stored choices × 16 candidates (their sampling and entity
    rows' rebuilding included, as training pays them)."""
    config = HmpConfig()
    weights = network_from("hmp-drl").state_dict()
    tasks = episode_tasks(EpisodePool(data.open().episode_ids()), 0, 1, 0, 2, lambda _: 0.5)
    trajectories = collect_parallel(data, config, weights, tasks, Backend(jobs=1), label_stride=1)
    sample = trajectories[0]
    memory = ReplayMemory(10_000, sample.robot.shape[1], sample.entities.shape[1], sample.entities.shape[2])
    for t in trajectories:
        t.push_to(memory)
    choices = Choices.concatenate([t.choices for t in trajectories if t.choices is not None])
    net, target = network_from("hmp-drl").to(device), network_from("hmp-drl").to(device)
    optimiser = torch.optim.SGD(net.parameters(), lr=0.001, momentum=0.9)
    rng = np.random.default_rng(0)
    discount = 0.99**0.75
    times: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(repeats):
        for ranked in (False, True):
            batch = memory.sample(rng, 100)
            start = time.perf_counter()
            targets = td_targets(target, batch, discount)
            tensors = [torch.from_numpy(a).to(device) for a in (batch.robot, batch.entities, batch.mask)]
            ranking = None
            if ranked:
                ranking = Ranking(choices.sample(rng, 16, 16, config.robot.radius_m), discount, 0.01, 1.0)
            sgd_step(net, optimiser, *tensors, targets, ranking)
            if device.type == "cuda":
                torch.cuda.synchronize()
            times[ranked].append(1000 * (time.perf_counter() - start))
    return float(np.median(times[False])), float(np.median(times[True]))


def matmul_gflops(rows: int, repeats: int = 30) -> float:
    """One core's float32 rate now, on the shape of φ_g's second layer over one step's rows."""
    x, w = torch.randn(rows, 300), torch.randn(200, 300)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        x @ w.T
        times.append(time.perf_counter() - start)
    return 2 * rows * 300 * 200 / float(np.median(times)) / 1e9


def floor(net: ValueNetwork, steps: dict[int, tuple[float, float]]) -> None:
    """The policy step's float32 floor: its network's multiply-adds at the matrix-product rate measured
    in this process (so under this machine's load now), against the step as measured."""
    fast = fold_for_inference(net, torch.float32)
    rows_24, _ = steps[8]
    gflops = matmul_gflops(int(81 * rows_24))
    fixed, per_row = fast.multiply_adds(0), fast.multiply_adds(1) - fast.multiply_adds(0)
    print(f"float32 floor at {gflops:.0f} GFLOP/s (one core's matrix product, measured now):")
    for per_type, (rows, measured) in steps.items():
        flops = 2 * 81 * fast.multiply_adds(rows)
        least = flops / gflops / 1e6
        print(f"  {3 * per_type:>2} per spawn: {flops / 1e9:.2f} GFLOP per step, floor {least:.2f} ms, "
              f"whole step {measured:.2f} ms = {measured / least:.2f}x the network's floor")  # fmt: skip
    budget = 3e-3 * gflops * 1e9 / (2 * 81)  # multiply-adds per candidate in 3 ms
    print(f"  3 ms at this rate fits ≤ {(budget - fixed) / per_row:.1f} entity rows a scene (network alone)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=8, help="episodes per collection measurement")
    parser.add_argument("--steps", type=int, default=300, help="policy steps per step measurement")
    parser.add_argument("--shards", type=Path, default=Path("data/helsinki/shards"))
    parser.add_argument("--episode-steps", type=int, default=250, help="steps per episode in the projection")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="collection workers to try")
    parser.add_argument("--lanes", type=int, nargs="+", default=[1, 4, 16, 64], help="lockstep N to try")
    parser.add_argument("--lockstep-episodes", type=int, default=64, help="episodes per lockstep round")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds of the lockstep table")
    parser.add_argument("--only-lockstep", action="store_true", help="measure the lockstep table alone")
    parser.add_argument("--device", choices=DEVICES, default="cpu", help="where the network runs")
    args = parser.parse_args()
    data = DataSpec((args.shards,))
    fix_threads(1)
    torch.manual_seed(0)
    net = network_from("hmp-drl")
    lanes = (args.lanes, args.lockstep_episodes, args.rounds, args.device)
    if args.only_lockstep:
        lockstep_table(data, min(args.workers), net.state_dict(), *lanes)
        return
    print("policy step (look-ahead + one forward pass over 81 candidates + env step), one core:")
    print(f"{'crowd':<16}{'rows':>6}{'eval-mode ms':>15}{'folded fp32 ms':>16}{'ratio':>8}")
    steps = {}
    for per_type in (4, 8):
        config = crowd_of(per_type)
        eager, rows = policy_step_ms(data, config, eager_value(net), args.steps)
        fast, _ = policy_step_ms(data, config, network_value(net), args.steps)
        steps[per_type] = (rows, fast)
        print(f"{3 * per_type:>2} per spawn{rows:>12.1f}{eager:>15.2f}{fast:>16.2f}{eager / fast:>7.1f}x")
    floor(net, steps)
    weights = net.state_dict()
    device = resolve_device(args.device)
    rates = {w: collection(data, w, args.episodes, weights, device=args.device) for w in args.workers}
    print(f"collection (paper's crowd, ε = 0.3), values on {device}:")
    for workers, (steps_s, episodes_h) in rates.items():
        print(f"  {workers} worker(s): {steps_s:7.0f} env steps/s, {episodes_h:7.0f} episodes/hour")
    most, least = max(rates), min(rates)
    print(f"  {most} : {least} workers = {rates[most][1] / rates[least][1]:.2f}x")
    lockstep = lockstep_table(data, least, weights, *lanes)
    fix_threads(2)
    batch, ranked = sgd_batch_ms(data, device)
    print(f"SGD step on 100 scenes (targets, forward, backward, update), 2 threads: {batch:.1f} ms "
          f"({100 / batch * 1000:.0f} samples/s)")  # fmt: skip
    print(f"  with the ranking loss (16 choices x 16 candidates): {ranked:.1f} ms = {ranked / batch:.2f}x")
    gain = max(lockstep.values())
    steps_s = rates[most][0] * max(gain, 1.0)  # lockstep's gain per worker, assumed to hold on every worker
    hours = projection(load_config("paper").train, steps_s, batch, args.episode_steps)
    collect_h, validate_h, il_h, rl_h = hours
    print(
        f"paper protocol (configs/paper.toml, episodes of {args.episode_steps} steps) on this machine with "
        f"{most} worker(s){' in lockstep' if gain > 1 else ''}: collection {collect_h:.1f} h + validation "
        f"{validate_h:.1f} h at {steps_s:.0f} env steps/s + imitation SGD {il_h:.1f} h + V-learning SGD "
        f"{rl_h:.1f} h = {sum(hours):.1f} h"
    )


def projection(paper: TrainConfig, steps_s: float, sgd_ms: float, episode_steps: int) -> tuple[float, ...]:
    """Hours of a protocol: collecting its episodes and running its validations (once after imitation,
    then every ``validation_interval`` V-learning episodes) at ``steps_s``, its imitation epochs over the
    demonstrations' states and its V-learning rounds' SGD steps at ``sgd_ms`` each."""
    episodes = paper.il_episodes + paper.rl_episodes
    validations = (1 + paper.rl_episodes // paper.validation_interval) * paper.validation_episodes
    il_steps = paper.il_episodes * episode_steps / paper.batch_size * paper.il_epochs
    rl_steps = paper.rl_episodes / paper.episodes_per_round * paper.train_batches
    seconds = [episodes * episode_steps / steps_s, validations * episode_steps / steps_s,
               il_steps * sgd_ms / 1000, rl_steps * sgd_ms / 1000]  # fmt: skip
    return tuple(s / 3600 for s in seconds)


if __name__ == "__main__":
    main()
