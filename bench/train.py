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
- collection: env steps/s and episodes/hour through :func:`hmp.learning.collect.collect_parallel` with 1 and 2
  workers (ε = 0.3, as mid-training), the ratio 2 : 1 workers;
- one SGD step (forward + backward) on a batch of 100 padded scenes, with the TD targets' forward pass,
  and the same step with the ranking loss of 16 stored choices × 16 candidates;
- from these, the projected wall time of the paper's protocol (3 000 imitation + 60 000 V-learning
  episodes) on this machine and on N workers, at ``--episode-steps`` steps per episode (default 250: the
  ORCA robot's mean time to goal here, 63 s; a random network's episodes end in a few dozen steps, so the
  collection's own mean would flatter the projection).

Usage: ``.venv/bin/python bench/train.py [--episodes 8]``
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
from hmp.learning.collect import collect_parallel, episode_tasks
from hmp.learning.config import HmpConfig
from hmp.learning.inference import fold_for_inference, network_value
from hmp.learning.model import ValueNetwork, network_from
from hmp.learning.policy import ValuePolicy
from hmp.learning.replay import ReplayMemory
from hmp.learning.train import Ranking, sgd_step, td_targets
from hmp.sim.crowd import CrowdConfig
from hmp.sim.env import CrowdNavEnv
from pipeline.jobs.backends import Backend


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
    policy = ValuePolicy(value, 0.99, epsilon=0.0)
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


def collection(data: DataSpec, workers: int, episodes: int, weights) -> tuple[float, float]:
    """Env steps/s and episodes/hour of ε-greedy collection."""
    ids = data.open().episode_ids()
    tasks = episode_tasks(ids, 0, 1, 0, episodes, lambda _: 0.3)
    backend = Backend(jobs=workers)
    collect_parallel(data, HmpConfig(), weights, tasks[:workers], backend)  # start the workers
    start = time.perf_counter()
    trajectories = collect_parallel(data, HmpConfig(), weights, tasks, backend)
    seconds = time.perf_counter() - start
    steps = sum(len(t.reward) for t in trajectories)
    return steps / seconds, episodes / seconds * 3600


def sgd_batch_ms(data: DataSpec, repeats: int = 30) -> tuple[float, float]:
    """Median ms of one TD step (targets from the target network, forward + backward + SGD update), and of
    the same step with the ranking loss of 16 stored choices × 16 candidates (their sampling and entity
    rows' rebuilding included, as training pays them)."""
    config = HmpConfig()
    weights = network_from("hmp-drl").state_dict()
    tasks = episode_tasks(data.open().episode_ids(), 0, 1, 0, 2, lambda _: 0.5)
    trajectories = collect_parallel(data, config, weights, tasks, Backend(jobs=1), label_stride=1)
    sample = trajectories[0]
    memory = ReplayMemory(10_000, sample.robot.shape[1], sample.entities.shape[1], sample.entities.shape[2])
    for t in trajectories:
        t.push_to(memory)
    choices = Choices.concatenate([t.choices for t in trajectories if t.choices is not None])
    net, target = network_from("hmp-drl"), network_from("hmp-drl")
    optimiser = torch.optim.SGD(net.parameters(), lr=0.001, momentum=0.9)
    rng = np.random.default_rng(0)
    discount = 0.99**0.75
    times: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(repeats):
        for ranked in (False, True):
            batch = memory.sample(rng, 100)
            start = time.perf_counter()
            targets = td_targets(target, batch, discount)
            tensors = (
                torch.from_numpy(batch.robot),
                torch.from_numpy(batch.entities),
                torch.from_numpy(batch.mask),
            )
            ranking = None
            if ranked:
                ranking = Ranking(choices.sample(rng, 16, 16, config.robot.radius_m), discount, 0.01, 1.0)
            sgd_step(net, optimiser, *tensors, targets, ranking)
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
    args = parser.parse_args()
    data = DataSpec((args.shards,))
    torch.set_num_threads(1)
    torch.manual_seed(0)
    net = network_from("hmp-drl")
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
    rates = {w: collection(data, w, args.episodes, weights) for w in (1, 2)}
    print("collection (paper's crowd, ε = 0.3):")
    for workers, (steps_s, episodes_h) in rates.items():
        print(f"  {workers} worker(s): {steps_s:7.0f} env steps/s, {episodes_h:7.0f} episodes/hour")
    print(f"  2 : 1 workers = {rates[2][1] / rates[1][1]:.2f}x")
    torch.set_num_threads(2)
    batch, ranked = sgd_batch_ms(data)
    print(f"SGD step on 100 scenes (targets, forward, backward, update), 2 threads: {batch:.1f} ms")
    print(f"  with the ranking loss (16 choices x 16 candidates): {ranked:.1f} ms = {ranked / batch:.2f}x")
    steps_s = rates[2][0]
    collect_hours = 63000 * args.episode_steps / steps_s / 3600
    sgd_hours = 60000 / 16 * 100 * batch / 1000 / 3600  # 100 batches per 16-episode round
    print(
        f"paper protocol (63 000 episodes of {args.episode_steps} steps): collection {collect_hours:.0f} h "
        f"+ SGD {sgd_hours:.1f} h on this 2-core machine; collection on N single-core workers "
        f"~{63000 * args.episode_steps / rates[1][0] / 3600:.0f}/N h"
    )


if __name__ == "__main__":
    main()
