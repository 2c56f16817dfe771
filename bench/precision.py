"""Which precision may value the look-ahead's candidates: action agreement with float32, and speed.

The ORCA robot drives val-split episodes (its path does not depend on the network, so every precision
sees the same states); at each step the shipped HMP-DRL network's greedy look-ahead action is computed in
float32, TF32 (CUDA only: float32 storage, 10-bit mantissa matrix products) and bf16, and each is compared
with float32's. A precision is safe here if it changes no action in the steps measured (bf16
changed a third of them on the CPU). Speed: the median time to value N scenes of 81 candidates in one
pass (:meth:`hmp.learning.inference.CandidateValues.many`), as lockstep collection batches them, against
one pass per scene over the same scenes, as one episode at a time values them.

Usage: ``.venv/bin/python bench/precision.py [--device cuda] [--steps 200]`` after ``make train-data``
(the shards default to those the splits were drawn from).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from network import median_ms  # bench/ is the script's own folder on sys.path

from hmp.data import DataSpec
from hmp.learning.config import DEVICES, load_config
from hmp.learning.device import resolve_device
from hmp.learning.inference import CandidateValues, fold_for_inference
from hmp.learning.saved import load_model
from hmp.learning.threads import fix_threads
from hmp.sim.config import SimConfig
from hmp.sim.controllers import OrcaRobot
from hmp.sim.env import CrowdNavEnv, Lookahead
from pipeline.frozen.manifests import splits_manifest_path


@contextmanager
def tf32(enabled: bool) -> Iterator[None]:
    """CUDA matrix products in TF32 while inside (no effect on the CPU)."""
    before = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = enabled
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32 = before


def drawn_shards(splits: Path) -> list[Path]:
    """The shards folders (``data/<city>/shards``) the splits table was drawn from, by its manifest."""
    manifest = json.loads(splits_manifest_path(splits).read_text())
    return [Path("data") / source["city"] / "shards" for source in manifest["shards"]]


def teacher_states(data: DataSpec, config: SimConfig, split: str | None, steps: int) -> list[Lookahead]:
    """The look-aheads of ``steps`` states the ORCA robot passes on the split's first episodes."""
    dataset = data.open()
    env = CrowdNavEnv(dataset, config)
    teacher, looks = OrcaRobot(), []
    for i, episode in enumerate(dataset.episode_ids(split)):
        env.reset(seed=i, options={"episode": episode})
        done = False
        while not done and len(looks) < steps:
            looks.append(env.lookahead())
            _, _, terminated, truncated, _ = env.step(teacher.act(env))
            done = terminated or truncated
        if len(looks) >= steps:
            return looks
    return looks


def greedy(values: CandidateValues, looks: list[Lookahead], discount: float) -> np.ndarray:
    """The look-ahead's action at each state: argmax R + discount · V (V left out where a step ends)."""
    scores = values.many([(look.robot, look.entities) for look in looks])
    pairs = zip(looks, scores, strict=True)
    return np.array([np.argmax(look.reward + discount * np.where(look.done, 0.0, v)) for look, v in pairs])


def pass_of(values: CandidateValues, looks: list[Lookahead]) -> Callable[[], object]:
    """One pass valuing these look-aheads' candidates together."""
    scenes = [(look.robot, look.entities) for look in looks]
    return lambda: values.many(scenes)


def passes_of(values: CandidateValues, looks: list[Lookahead]) -> Callable[[], object]:
    """One pass per look-ahead, as one episode at a time values them."""
    return lambda: [values(look.robot, look.entities) for look in looks]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=Path("reports/models/hmp-drl.pt"))
    parser.add_argument(
        "--data", type=Path, nargs="+", help="shards (default: those the splits were drawn from)"
    )
    parser.add_argument("--splits", type=Path, default=Path("data/train-data/splits/splits.parquet"))
    parser.add_argument("--split", default="val", help="the states' split (a precision is a setting: val)")
    parser.add_argument("--steps", type=int, default=200, help="teacher states compared")
    parser.add_argument("--scenes", type=int, nargs="+", default=[1, 16, 64], help="scenes per pass timed")
    parser.add_argument("--device", choices=DEVICES, default="cpu")
    args = parser.parse_args()
    device = resolve_device(args.device)
    fix_threads(1)
    model = load_model(args.model)
    config = model.observing(load_config("protocol"))  # shown and scored as the network was trained
    discount = model.discount.per_step
    shards = args.data or drawn_shards(args.splits)
    looks = teacher_states(DataSpec(tuple(shards), args.splits), config, args.split, args.steps)
    float32 = CandidateValues(fold_for_inference(model.net, torch.float32, device))
    bf16 = CandidateValues(fold_for_inference(model.net, torch.bfloat16, device))
    precisions = {"float32": (float32, False), "bf16": (bf16, False)}
    if device.type == "cuda":
        precisions["tf32"] = (float32, True)
    with tf32(False):
        reference = greedy(float32, looks, discount)
    rows = np.mean([look.entities.shape[1] for look in looks])
    print(f"{args.model} on {device} ({torch.cuda.get_device_name() if device.type == 'cuda' else 'CPU'}), "
          f"{len(looks)} ORCA-driven states, entity rows mean {rows:.1f}")  # fmt: skip
    print(f"{'precision':<10}{'actions changed':>17}")
    for name, (values, use_tf32) in precisions.items():
        with tf32(use_tf32):
            changed = int(np.sum(greedy(values, looks, discount) != reference))
        print(f"{name:<10}{f'{changed} of {len(looks)}':>17}")
    print("ms per scene: the first N states valued in one pass, and one pass each (as one episode at a time)")
    print(f"{'precision':<10}" + "".join(f"{f'N = {n}: one':>14}{'each':>8}{'gain':>7}" for n in args.scenes))
    for name, (values, use_tf32) in precisions.items():
        cells = []
        with tf32(use_tf32):
            for n in args.scenes:
                together = median_ms(pass_of(values, looks[:n]), 10, device) / n
                each = median_ms(passes_of(values, looks[:n]), 10, device) / n
                cells.append(f"{together:>14.2f}{each:>8.2f}{each / together:>6.2f}x")
        print(f"{name:<10}" + "".join(cells))


if __name__ == "__main__":
    main()
