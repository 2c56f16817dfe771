"""How exploration spoils long episodes: the ORCA robot (the imitation teacher) with a random action taken
with probability ε, on the first N train episodes of the training data, counted by outcome; the random action
uniform over the 81 (the paper's) or over those whose look-ahead step does not collide ("safe").

V-learning learns the value of the ε-greedy policy that collects its episodes; when even the teacher fails
at some ε, values learnt at that ε describe a robot that cannot get anywhere (see reports/README.md).

Usage: ``.venv/bin/python bench/exploration.py [--episodes 20] [--epsilons 0 0.02 0.05 0.1 0.2 0.5]
[--exploration uniform safe] [--config protocol]`` after ``make train-data``.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np
from precision import drawn_shards  # bench/ is the script's own folder on sys.path

from hmp.evaluation.evaluate import episode_seed
from hmp.learning.config import EXPLORATION, load_config
from hmp.learning.policy import explore
from hmp.sim.controllers import OrcaRobot
from hmp.sim.env import CrowdNavEnv
from hmp.sim.rollout import run_episode
from pipeline.frozen.dataset import Dataset


class Exploring:
    """A policy that takes a random action (:func:`hmp.learning.policy.explore`) with probability ε, else the
    teacher's."""

    def __init__(self, teacher: OrcaRobot, epsilon: float, rng: np.random.Generator, exploration: str):
        self.teacher, self.epsilon, self.rng, self.exploration = teacher, epsilon, rng, exploration

    def act(self, env: CrowdNavEnv) -> int:
        action = self.teacher.act(env)  # always asked, so the teacher's state follows the episode
        if self.rng.random() < self.epsilon:
            return explore(env, self.rng, self.exploration)
        return action


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--epsilons", type=float, nargs="+", default=[0, 0.02, 0.05, 0.1, 0.2, 0.5])
    parser.add_argument("--exploration", nargs="+", default=list(EXPLORATION), choices=EXPLORATION)
    parser.add_argument(
        "--data", type=Path, nargs="+", help="shards (default: those the splits were drawn from)"
    )
    parser.add_argument("--splits", type=Path, default=Path("data/train-data/splits/splits.parquet"))
    parser.add_argument("--config", default="protocol", help="the crowd and robot (a name under configs/)")
    args = parser.parse_args()
    dataset = Dataset(args.data or drawn_shards(args.splits), splits=args.splits)
    env = CrowdNavEnv(dataset, load_config(args.config))
    ids = dataset.episode_ids("train")[: args.episodes]
    print(f"ORCA robot with ε-random actions, {len(ids)} train episodes, {args.config}'s crowd")
    for exploration in args.exploration:
        for epsilon in args.epsilons:
            outcomes: Counter[str] = Counter()
            for i, episode in enumerate(ids):
                policy = Exploring(OrcaRobot(), epsilon, np.random.default_rng(i), exploration)
                result = run_episode(env, policy, episode, episode_seed(episode, 0))
                outcomes[result.outcome + (f" ({result.hit})" if result.hit else "")] += 1
            counts = ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items()))
            print(f"{exploration:<8} ε = {epsilon:<5} {counts}")


if __name__ == "__main__":
    main()
