"""Value-network speed on one core: the eval-mode float32 forward of the 81 look-ahead candidates against
the folded float32 and bf16 paths (:func:`hmp.learning.inference.fold_for_inference`) and the same folded
float32 layers through onnxruntime (:mod:`hmp.learning.onnx_values`, what training's collection runs on a
CPU) at 12, 24 and 40 entity rows, a training batch's forward and backward, and, where the Helsinki dataset
is built, the whole policy step at 24 agents per spawn.

Inputs have the env's layout and ranges (robot-centric, d_g up to 200 m, entities within the 10 m sensing
range); batch norm holds the statistics of a training-mode pass over them, as after training. 40 rows is
the most with 24 agents alive (24 + 16 obstacle sectors); 28 is the observation's default padding.

Usage: ``.venv/bin/python bench/network.py [--repeats 200]``
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from hmp.learning.inference import CandidateValues, fold_for_inference, network_value
from hmp.learning.model import ValueNetwork, preset
from hmp.learning.threads import fix_threads
from hmp.sim.config import SimConfig
from hmp.sim.crowd import CrowdConfig
from hmp.sim.env import CrowdNavEnv
from pipeline.frozen.dataset import Dataset

CANDIDATES = 81


def median_ms(run: Callable[[], object], repeats: int, device: torch.device | None = None) -> float:
    """Median wall time of ``run`` after a warm-up (oneDNN builds a kernel per new shape on first use),
    waiting for a CUDA ``device`` to finish each run."""
    for _ in range(10):
        run()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        if device is not None and device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return 1000 * float(np.median(times))


def scenes(rng: np.random.Generator, count: int, rows: int) -> tuple[np.ndarray, np.ndarray]:
    """``(count, 14)`` robot and ``(count, rows, 11)`` entity states with the observation's layout."""
    robot = np.zeros((count, 14))
    robot[:, 0] = rng.uniform(1, 200, count)  # d_g
    robot[:, 1], robot[:, 3] = 3.0, 0.3  # v_pref, r
    robot[:, 2] = rng.uniform(-np.pi, np.pi, count)
    robot[:, 4:6] = rng.normal(0, 1.5, (count, 2))
    robot[:, 6:] = rng.uniform(-15, 15, (count, 8))  # checkpoint features
    entities = np.zeros((count, rows, 11))
    entities[..., :2] = rng.uniform(-10, 10, (count, rows, 2))
    entities[..., 2:4] = rng.normal(0, 1, (count, rows, 2))
    entities[..., 4] = rng.uniform(0.1, 0.6, (count, rows))
    entities[..., 5] = np.linalg.norm(entities[..., :2], axis=-1)
    entities[..., 6] = entities[..., 4] + 0.3
    entities[..., 7:] = np.eye(4)[rng.integers(0, 4, (count, rows))]
    return robot, entities


def tensors(robot: np.ndarray, entities: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.tensor(robot, dtype=torch.float32), torch.tensor(entities, dtype=torch.float32)


def candidates(rng: np.random.Generator, rows: int) -> tuple[np.ndarray, np.ndarray]:
    """One step's 81 candidates: one scene seen from 81 nearby robot states (≤ 0.75 m apart)."""
    robot, entities = scenes(rng, 1, rows)
    robot = robot.repeat(CANDIDATES, 0)
    robot[:, 0] += rng.uniform(-0.75, 0.75, CANDIDATES)
    robot[:, 4:6] = rng.normal(0, 1.5, (CANDIDATES, 2))
    entities = entities.repeat(CANDIDATES, 0)
    entities[..., :2] += rng.uniform(-0.75, 0.75, (CANDIDATES, 1, 2))
    entities[..., 5] = np.linalg.norm(entities[..., :2], axis=-1)
    return robot, entities


def calibrated(rng: np.random.Generator) -> ValueNetwork:
    """HMP-DRL with the batch-norm statistics of one training-mode pass over 200 padded scenes."""
    torch.manual_seed(0)
    net = ValueNetwork(preset("hmp-drl"))
    robot, entities = tensors(*scenes(rng, 200, 28))
    mask = torch.arange(28) < torch.tensor(rng.integers(1, 29, 200))[:, None]
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm1d):
            module.momentum = 1.0  # this pass's statistics, not a blend with the initial ones
    with torch.no_grad():
        net.train()(robot, entities, mask)
    return net.eval()


def candidate_times(net: ValueNetwork, rows: int, rng: np.random.Generator, repeats: int) -> list[float]:
    """ms of the eval-mode forward (float32, and under bf16 autocast), the folded float32 and bf16 paths
    and onnxruntime's, torch's folded float32 ÷ onnxruntime, and the bf16 and onnxruntime paths' errors
    / max |V|. The torch and onnxruntime paths alternate, so that the machine's load falls on both."""
    robot, entities = candidates(rng, rows)
    robot_t, entities_t = tensors(robot, entities)
    mask = torch.ones(CANDIDATES, rows, dtype=torch.bool)
    fast = CandidateValues(fold_for_inference(net, torch.bfloat16))
    folded = CandidateValues(fold_for_inference(net, torch.float32))
    onnx = network_value(net, runtime="onnxruntime")
    with torch.inference_mode():
        eval_ms = median_ms(lambda: net(robot_t, entities_t, mask), max(repeats // 4, 20))
        reference = net(robot_t, entities_t, mask).double().numpy()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            autocast_ms = median_ms(lambda: net(robot_t, entities_t, mask), max(repeats // 4, 20))
    pairs = [
        (
            median_ms(lambda: folded(robot, entities), repeats // 4),
            median_ms(lambda: onnx(robot, entities), repeats // 4),
        )
        for _ in range(4)
    ]
    folded_ms, onnx_ms = (float(np.median(times)) for times in zip(*pairs, strict=True))
    fast_ms = median_ms(lambda: fast(robot, entities), repeats)
    scale = np.abs(reference).max()
    fast_error = np.abs(fast(robot, entities) - reference).max() / scale
    onnx_error = np.abs(onnx(robot, entities) - reference).max() / scale
    return [eval_ms, autocast_ms, folded_ms, fast_ms, onnx_ms, folded_ms / onnx_ms, fast_error, onnx_error]


def inference_table(net: ValueNetwork, rng: np.random.Generator, repeats: int) -> None:
    columns = [
        "eval fp32 ms",
        "autocast ms",
        "folded fp32 ms",
        "fast bf16 ms",
        "onnxruntime ms",
        "folded ÷ ort",
        "bf16 |ΔV|/max",
        "ort |ΔV|/max",
    ]
    print(f"{'81 candidates':<15}" + "".join(f"{c:>16}" for c in columns))
    for rows in (12, 24, 40):
        *times_ms, ratio, fast_error, onnx_error = candidate_times(net, rows, rng, repeats)
        times = "".join(f"{ms:>16.2f}" for ms in times_ms)
        print(f"{f'n = {rows}':<15}{times}{ratio:>16.2f}{fast_error:>16.4f}{onnx_error:>16.2e}")


def training_batch(net: ValueNetwork, rng: np.random.Generator, repeats: int) -> None:
    """Forward, and forward + backward + SGD step, on 100 scenes padded to 28 rows (10-28 in use), in
    float32 and under bf16 autocast."""
    robot, entities = tensors(*scenes(rng, 100, 28))
    mask = torch.arange(28) < torch.tensor(rng.integers(10, 29, 100))[:, None]
    targets = torch.tensor(rng.uniform(-1, 1, 100), dtype=torch.float32)
    net = net.train()
    optimiser = torch.optim.SGD(net.parameters(), lr=0.001)

    def step(autocast: bool) -> None:
        optimiser.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            loss = torch.nn.functional.mse_loss(net(robot, entities, mask).float(), targets)
        loss.backward()
        optimiser.step()

    def forward(autocast: bool) -> None:
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            net(robot, entities, mask)

    print(f"training batch, 100 scenes × 28 rows ({int(mask.sum())} in use):")
    for autocast in (False, True):
        times = [
            median_ms(functools.partial(run, autocast), max(repeats // 4, 20)) for run in (forward, step)
        ]
        ahead, both = times
        name = "bf16 autocast" if autocast else "float32"
        print(f"  {name:<14} forward {ahead:.2f} ms, forward + backward + SGD step {both:.2f} ms")


def policy_step(net: ValueNetwork, shards: Path, steps: int) -> None:
    """Look-ahead + one pass over the 81 candidates + env step, 8 + 8 + 8 per spawn, greedy on R + γV as
    the value policy acts (the network untrained: its choices only steer the robot somewhere), with torch's
    folded float32 values and with onnxruntime's, the same steps each, three rounds alternating."""
    crowd = dataclasses.replace(CrowdConfig(), adults_per_spawn=8, bicycles_per_spawn=8, children_per_spawn=8)
    dataset = Dataset([shards])
    episodes = dataset.episode_ids()
    env = CrowdNavEnv(dataset, SimConfig(crowd=crowd))
    runtimes = {
        "torch": CandidateValues(fold_for_inference(net)),
        "onnxruntime": network_value(net, runtime="onnxruntime"),
    }
    parts: dict[str, dict[str, list[float]]] = {
        name: {"look-ahead": [], "network": [], "step": []} for name in runtimes
    }
    rows: list[int] = []
    for _ in range(3):
        for name, values_of in runtimes.items():
            env.reset(seed=0, options={"episode": episodes[0]})
            done = 0
            for i in range(steps + 20):
                start = time.perf_counter()
                look = env.lookahead()
                middle = time.perf_counter()
                values = values_of(look.robot, look.entities)
                chosen = time.perf_counter()
                returns = look.reward + np.where(look.done, 0.0, 0.99 * values)  # no value after an end
                _, _, terminated, truncated, _ = env.step(int(np.argmax(returns)))
                end = time.perf_counter()
                if i >= 20:  # warm: the first calls build kernels and numba caches
                    for part, ms in zip(
                        parts[name], (middle - start, chosen - middle, end - chosen), strict=True
                    ):
                        parts[name][part].append(1000 * ms)
                    rows.append(look.entities.shape[1])
                if terminated or truncated:
                    done += 1
                    env.reset(seed=done, options={"episode": episodes[done % len(episodes)]})
    print(
        f"policy step, 8 + 8 + 8 per spawn, {steps} Helsinki steps × 3 per runtime, entity rows mean "
        f"{np.mean(rows):.1f} max {max(rows)}:"
    )
    whole = {}
    for name, timed in parts.items():
        medians = {part: float(np.median(ms)) for part, ms in timed.items()}
        whole[name] = float(np.median(np.sum([timed[part] for part in timed], axis=0)))
        print(
            f"  {name:<12}"
            + ", ".join(f"{k} {v:.2f}" for k, v in medians.items())
            + f", whole {whole[name]:.2f} ms"
        )
    print(f"  whole step, torch ÷ onnxruntime: {whole['torch'] / whole['onnxruntime']:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--steps", type=int, default=300, help="policy steps on the Helsinki dataset")
    parser.add_argument("--shards", type=Path, default=Path("data/helsinki/shards"))
    args = parser.parse_args()
    fix_threads(1)
    rng = np.random.default_rng(0)
    net = calibrated(rng)
    load = os.getloadavg()[0]  # other work on the machine slows every row alike: say how busy it was
    print(
        f"torch {torch.__version__}, one thread, HMP-DRL network (25 → … → 114 → 1); load average {load:.1f}"
    )
    inference_table(net, rng, args.repeats)
    if args.shards.exists():
        policy_step(net, args.shards, args.steps)
    else:
        print(f"policy step: skipped, no {args.shards} (make dataset CITY=helsinki)")
    training_batch(net, rng, args.repeats)


if __name__ == "__main__":
    main()
