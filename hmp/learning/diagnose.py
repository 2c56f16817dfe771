"""A learning diagnosis: where a value network stands against its ORCA teacher on held-out episodes.

Trained policies that stop and wait are the symptom; this measures the causes, before and after a change:

- **Teacher episodes** (the ORCA robot drives): V(s_t) against the discounted return from s_t (RMSE and bias,
  over episodes that ended, since a timeout's return is cut off); the value gap between the best and the
  second-best of the 81 look-ahead scores (the margin by which the greedy choice is made); and how often the
  greedy look-ahead's best action is the teacher's (top-1) or the teacher's is among its best three (top-3).
- **Greedy rollouts** of the same episodes and crowds: outcomes, and the stall rate: the share of episodes in
  which the robot stands (speed below ``STALL_SPEED_M_S``) for ``STALL_STEPS`` steps in a row more than
  ``STALL_GOAL_M`` from the goal with no agent within ``STALL_CLEAR_M``: waiting for nothing. Each stall
  has a cause, read where it starts (:func:`stall_cause`): at a checkpoint's edge, against a wall, or in
  the open.

The teacher's and the learner's episodes meet the same crowds (seeds as in evaluation), so a difference in
outcome is the policy's.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from hmp.data import DataSpec
from hmp.evaluation.evaluate import episode_seed, select_episodes
from hmp.learning.collect import Recorder
from hmp.learning.inference import network_value
from hmp.learning.policy import ValuePolicy
from hmp.learning.saved import load_model
from hmp.learning.threads import start_episode_worker
from hmp.sim import checkpoints as cp
from hmp.sim.config import SimConfig
from hmp.sim.controllers import teacher
from hmp.sim.env import CrowdNavEnv
from hmp.sim.rollout import EpisodeResult, Observation, run_episode
from pipeline.base.atomic import write_json
from pipeline.base.backends import Backend, parallel

STALL_STEPS = 20
STALL_SPEED_M_S = 0.05
STALL_GOAL_M = 5.0
STALL_CLEAR_M = 2.0
STALL_WALL_GAP_M = 0.2
STALL_CAUSES = ("checkpoint edge", "wall", "open")
CHUNK_EPISODES = 4


@dataclass(frozen=True)
class EpisodeDiagnosis:
    """One (episode, crowd): the teacher's episode scored by the network, and the network's own episode."""

    episode_id: str
    crowd: int
    teacher_outcome: str
    values: tuple[float, ...]
    """V(s_t) at every state of the teacher's episode."""
    returns: tuple[float, ...]
    """The discounted return from each of those states."""
    gaps: tuple[float, ...]
    """Best minus second-best look-ahead score at each teacher step."""
    top1: int
    top3: int
    greedy_outcome: str
    longest_stall: int
    """The longest run of steps standing far from the goal with no agent near (see the module docstring)."""
    stall_cause: str | None = None
    """:func:`stall_cause` where the longest stall began; None without one."""


class _ScoredTeacher:
    """The network's teacher (an ORCA robot) driving, while the learned look-ahead scores every state it
    passes."""

    def __init__(self, learned: ValuePolicy, kind: str) -> None:
        self.teacher, self.learned = teacher(kind), learned
        self.gaps: list[float] = []
        self.top1 = self.top3 = 0

    def act(self, env: CrowdNavEnv) -> int:
        action = self.teacher.act(env)
        scores = self.learned.scores(env)
        best = np.argsort(-scores)[:3]
        self.gaps.append(float(scores[best[0]] - scores[best[1]]))
        self.top1 += int(action == best[0])
        self.top3 += int(action in best)
        return action


def stall_cause(env: CrowdNavEnv) -> str:
    """Why a robot standing still may see nothing better, in :data:`STALL_CAUSES`' order: one of its steps
    would enter an unvisited checkpoint without colliding (the look-ahead weighs R_cp against the value's
    fall as the next checkpoint is selected); it stands within ``STALL_WALL_GAP_M`` of an obstacle (the
    steps toward its goal and checkpoint are blocked); or neither."""
    look = env.lookahead()
    entering = cp.visit(env.checkpoints, env.visited, look.scene.robot_position).entered & ~look.collision
    if entering.any():
        return STALL_CAUSES[0]
    gap = float(env.field.clearance(env.robot.position[None])[0]) - env.config.robot.radius_m
    return STALL_CAUSES[1] if gap < STALL_WALL_GAP_M else STALL_CAUSES[2]


def checkpoint_hidden(env: CrowdNavEnv) -> bool:
    """Whether the straight drive to the network's next checkpoint (the first selected, or the goal past
    the last) would hit a static obstacle before entering it: the checkpoint features point through a
    building, and the way round is on no input."""
    position = env.robot.position
    first = cp.select(env.checkpoints, env.last_checkpoint, position, env.config.checkpoints)[0]
    centres, radii = env.checkpoints.table
    offset = centres[first] - position
    distance = float(np.linalg.norm(offset))
    if distance <= radii[first]:
        return False
    edge = position + offset * (1 - radii[first] / distance)
    return float(env.field.min_gap_along(position, edge, env.config.robot.radius_m)) <= 0


class StallWatch:
    """Observer: the longest run of steps that stand still far from the goal with no agent near, the
    cause where it began and whether its next checkpoint was hidden there (:func:`checkpoint_hidden`)."""

    def __init__(self) -> None:
        self.run = self.longest = 0
        self.cause: str | None = None
        self.longest_cause: str | None = None
        self.hidden = self.longest_hidden = False

    def started(self, env: CrowdNavEnv, observation: Observation) -> None:
        self.run = self.longest = 0
        self.cause = self.longest_cause = None
        self.hidden = self.longest_hidden = False

    def stepped(
        self, env: CrowdNavEnv, observation: Observation, reward: float, info: dict, done: bool
    ) -> None:
        position = env.robot.position
        agents = env.crowd.positions
        nearest = float(np.min(np.linalg.norm(agents - position, axis=1))) if len(agents) else math.inf
        standing = float(np.linalg.norm(env.robot.velocity)) < STALL_SPEED_M_S
        far = float(np.linalg.norm(env.goal - position)) > STALL_GOAL_M
        self.run = self.run + 1 if standing and far and nearest > STALL_CLEAR_M else 0
        if self.run == 1 and not done:
            self.cause, self.hidden = stall_cause(env), checkpoint_hidden(env)
        if self.run > self.longest:
            self.longest, self.longest_cause, self.longest_hidden = self.run, self.cause, self.hidden

    @property
    def stall(self) -> str | None:
        """The cause of the longest stall, None if no run reached ``STALL_STEPS``."""
        return self.longest_cause if self.longest >= STALL_STEPS else None


def diagnose_chunk(
    data: DataSpec, config: SimConfig, checkpoint: Path, episode_ids: Sequence[str], seed: int, crowd: int
) -> list[EpisodeDiagnosis]:
    """One work item: each episode once with the teacher and once with the greedy network."""
    start_episode_worker()
    model = load_model(checkpoint)
    model.net.eval()
    config = model.observing(config)  # refuses another step than the network's
    policy = ValuePolicy(network_value(model.net), model.discount)
    discount = model.discount.per_step
    env = CrowdNavEnv(data.open(), config)
    out = []
    for episode_id in episode_ids:
        episode_seed_ = episode_seed(episode_id, seed, crowd)
        scored, recorder = _ScoredTeacher(policy, model.teacher), Recorder()
        taught = run_episode(env, scored, episode_id, episode_seed_, recorder)
        trajectory = recorder.trajectory(0, taught)
        with torch.no_grad():
            values = model.net(
                *(torch.from_numpy(a) for a in (trajectory.robot, trajectory.entities, trajectory.mask))
            )
        watch = StallWatch()
        greedy: EpisodeResult = run_episode(env, policy, episode_id, episode_seed_, watch)
        out.append(
            EpisodeDiagnosis(
                episode_id,
                crowd,
                taught.outcome,
                tuple(values.double().tolist()),
                tuple(trajectory.returns(discount).tolist()),
                tuple(scored.gaps),
                scored.top1,
                scored.top3,
                greedy.outcome,
                watch.longest,
                watch.stall,
            )
        )
    return out


@dataclass(frozen=True)
class Diagnosis:
    """The summary of a diagnosis over many (episode, crowd) trials."""

    checkpoint: str
    trials: int
    teacher_steps: int
    teacher_outcomes: dict[str, int]
    value_rmse: float
    """Over the states of teacher episodes that ended (not timed out)."""
    value_bias: float
    """Mean of V − return over the same states: > 0 is optimism."""
    gap_median: float
    gap_mean: float
    top1: float
    top3: float
    greedy_outcomes: dict[str, int]
    stall_rate: float
    """Share of greedy episodes with a stall (see the module docstring)."""
    stall_causes: dict[str, int] = field(default_factory=dict)
    """Stalled episodes by the cause of their longest stall (none in a summary from before causes)."""

    def lines(self) -> list[str]:
        """The summary for people."""
        share = {k: v / self.trials for k, v in self.greedy_outcomes.items()}
        return [
            f"{self.checkpoint}: {self.trials} trials, {self.teacher_steps} teacher steps",
            f"V against the discounted return: RMSE {self.value_rmse:.3f}, bias {self.value_bias:+.3f}",
            f"value gap best - second: median {self.gap_median:.4f}, mean {self.gap_mean:.4f}",
            f"agreement with the teacher's action: top-1 {self.top1:.3f}, top-3 {self.top3:.3f}",
            "greedy: "
            + ", ".join(f"{k} {v:.3f}" for k, v in sorted(share.items()))
            + f"; stall rate {self.stall_rate:.3f}"
            + (f" ({', '.join(f'{k} {v}' for k, v in sorted(self.stall_causes.items()))})"
               if self.stall_causes else ""),
        ]  # fmt: skip


def summarise(checkpoint: str, episodes: Sequence[EpisodeDiagnosis]) -> Diagnosis:
    """Pool the trials' steps and outcomes."""
    ended = [e for e in episodes if e.teacher_outcome != "timeout"]
    errors = np.concatenate([np.subtract(e.values, e.returns) for e in ended]) if ended else np.zeros(0)
    gaps = np.concatenate([e.gaps for e in episodes]) if episodes else np.zeros(0)
    steps = len(gaps)
    return Diagnosis(
        checkpoint=checkpoint,
        trials=len(episodes),
        teacher_steps=steps,
        teacher_outcomes=dict(Counter(e.teacher_outcome for e in episodes)),
        value_rmse=float(np.sqrt(np.mean(errors**2))) if len(errors) else math.nan,
        value_bias=float(np.mean(errors)) if len(errors) else math.nan,
        gap_median=float(np.median(gaps)) if steps else math.nan,
        gap_mean=float(np.mean(gaps)) if steps else math.nan,
        top1=sum(e.top1 for e in episodes) / max(1, steps),
        top3=sum(e.top3 for e in episodes) / max(1, steps),
        greedy_outcomes=dict(Counter(e.greedy_outcome for e in episodes)),
        stall_rate=sum(e.longest_stall >= STALL_STEPS for e in episodes) / max(1, len(episodes)),
        stall_causes=dict(Counter(e.stall_cause for e in episodes if e.stall_cause is not None)),
    )


def diagnose(
    data: DataSpec,
    config: SimConfig,
    checkpoint: Path,
    out: Path | None = None,
    split: str | None = "val",
    episodes: int | None = None,
    crowds: int = 1,
    seed: int = 0,
    backend: Backend | None = None,
    progress: bool = True,
) -> Diagnosis:
    """Diagnose ``checkpoint`` on ``split`` (``episodes`` of it, each against ``crowds`` crowds); write the
    summary and every trial to ``out`` (JSON) if given. ``progress`` shows a bar of trials."""
    load_model(checkpoint).observing(config)  # a bad file or another step stops here, not in every worker
    backend = backend or Backend()
    ids = select_episodes(data.open(), split, episodes, seed)
    chunks = [
        (ids[i : i + CHUNK_EPISODES], c) for c in range(crowds) for i in range(0, len(ids), CHUNK_EPISODES)
    ]
    runner = parallel(backend, len(chunks))
    trials: list[EpisodeDiagnosis] = []
    with tqdm(total=len(ids) * crowds, desc="diagnose", unit="trial", disable=not progress) as bar:
        for part in runner((diagnose_chunk, (data, config, checkpoint, c, seed, k), {}) for c, k in chunks):
            trials += part
            bar.update(len(part))
    trials.sort(key=lambda t: (t.crowd, t.episode_id))
    summary = summarise(str(checkpoint), trials)
    if out is not None:
        write_json(out, {"summary": asdict(summary), "trials": [asdict(t) for t in trials]})
    return summary


def read_diagnosis(path: Path) -> Diagnosis:
    """A summary written by :func:`diagnose`."""
    return Diagnosis(**json.loads(path.read_text())["summary"])
