"""Why a trained network's trials fail, one cause each, and the worst of them drawn.

An evaluation's failing trials are replayed (episodes and crowds are seeded, so the replay is the trial)
with watches on the robot, and each is put down to one of :data:`CAUSES`: what it hit, and whether a
building hid the next checkpoint from where the last step began (:func:`~hmp.learning.diagnose.
checkpoint_hidden`: the straight drive to it hits an obstacle, so the way round is on none of the paper's
inputs); or, for a timeout, where its longest stall was (:func:`~hmp.learning.diagnose.stall_cause`: at a
wall, at a checkpoint's edge, in the open) and whether a building hid the checkpoint there. A timeout
without a stall of :data:`~hmp.learning.diagnose.STALL_STEPS` ran out of time moving, or held by agents
(a stall with an agent near is no stall). ``make reproduce`` tabulates the causes under the unseen-city and
leave-one-city-out tables and draws the :func:`worst` five; ``bench/stalls.py`` prints more of each stall.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from hmp.data import DataSpec
from hmp.errors import EvaluationError
from hmp.evaluation.evaluate import episode_seed
from hmp.evaluation.metrics import WS_WEIGHTS
from hmp.evaluation.render import render_still
from hmp.learning.diagnose import StallWatch, checkpoint_hidden
from hmp.learning.policy import ValuePolicy
from hmp.learning.saved import load_greedy_policy, load_model
from hmp.sim import checkpoints as cp
from hmp.sim.config import SimConfig
from hmp.sim.env import SELF_FEATURES, CrowdNavEnv, Lookahead
from hmp.sim.rollout import EpisodeResult, Observation, run_episode
from pipeline.base.atomic import file_sha256, write_json
from pipeline.base.backends import Backend, parallel
from pipeline.base.images import write_jpeg

Trial = tuple[str, int]
"""An episode and its crowd."""
HITS = {"O": "a building", "A": "an adult", "B": "a bicycle", "C": "a child"}
CAUSES = (
    "hit a building the path turns behind",
    "hit a building",
    "hit an adult",
    "hit a bicycle",
    "hit a child",
    "stalled at a building the path turns behind",
    "stalled at a wall",
    "stalled at a checkpoint's edge",
    "stalled in the open",
    "out of time, no stall",
)
"""A failure's causes, in the order the tables list them."""
WORST = 5
"""Failures drawn per table."""


class StallLook(NamedTuple):
    """What the greedy look-ahead saw where a stall began."""

    clearance_m: float
    """The robot's gap to the nearest obstacle."""
    colliding: int
    """Candidates (of 81) whose step the look-ahead ends in a collision."""
    margin: float
    """Standing's score above the best moving candidate's."""
    aimed: bool
    """Whether the first checkpoint slot showed a visible path point (``aim = "visible"`` found one in
    reach) instead of c_s."""
    aim_m: float
    """The distance to what that slot showed."""


class HitLook(NamedTuple):
    """What the greedy look-ahead saw in the state whose step collided: whether the collision was the
    network's choice among safe steps, or the robot was cornered."""

    colliding: int
    """Candidates (of 81) whose step the look-ahead ends in a collision."""
    foreseen: bool
    """Whether the look-ahead ended the chosen step in a collision (an agent it predicts at constant
    velocity may turn into the robot unforeseen; a building never moves)."""
    margin: float
    """The chosen step's score above the best step the look-ahead keeps clear; NaN where none is."""


class Remembering:
    """A greedy network policy that keeps the scores and look-ahead of its last choice.

    A watch that needs the look-ahead of the state the next choice is made in asks :meth:`scored`, and
    :meth:`act` then chooses from those scores instead of scoring the same state twice.
    """

    def __init__(self, policy: ValuePolicy) -> None:
        self.policy = policy
        self.last: tuple[np.ndarray, Lookahead] | None = None
        self.chosen = -1
        self._ahead: tuple[np.ndarray, Lookahead] | None = None

    def scored(self, env: CrowdNavEnv) -> tuple[np.ndarray, Lookahead]:
        """The scores and look-ahead of ``env``'s present state, kept for the choice made in it."""
        self._ahead = self.policy.scored(env)
        return self._ahead

    def act(self, env: CrowdNavEnv) -> int:
        self.last = self.policy.scored(env) if self._ahead is None else self._ahead
        self._ahead = None
        self.chosen = int(np.argmax(self.last[0]))
        return self.chosen

    def hit_look(self) -> HitLook:
        """:class:`HitLook` of the last choice."""
        assert self.last is not None, "no step chosen yet"
        scores, look = self.last
        clear = ~look.collision
        margin = float(scores[self.chosen] - scores[clear].max()) if clear.any() else float("nan")
        return HitLook(int(look.collision.sum()), bool(look.collision[self.chosen]), margin)


class Replayed(NamedTuple):
    """One trial replayed: its outcome, its longest stall's cause (None under ``STALL_STEPS``), that
    stall's length and whether a building hid its next checkpoint where it began; what the last step hit
    (None without a collision) and whether the checkpoint was hidden from where that step began."""

    outcome: str
    cause: str | None
    length: int
    hidden: bool
    hit: str | None
    hidden_at_end: bool
    look: StallLook | None
    """The look-ahead where the longest stall began."""
    hit_look: HitLook | None = None
    """The look-ahead of the step that collided (None without a collision)."""


def stall_look(env: CrowdNavEnv, acting: Remembering, observation: Observation) -> StallLook:
    """The look-ahead in ``env``'s present state, kept for ``acting``'s next choice; ``observation`` is
    that state's, whose robot row holds the first checkpoint slot as the network saw it."""
    scores, look = acting.scored(env)
    moving = env.actions.speed_m_s > 0
    clearance = float(env.field.clearance(env.robot.position)) - env.config.robot.radius_m
    aim = observation["robot"]
    distance, radius = aim[SELF_FEATURES], aim[SELF_FEATURES + cp.FEATURES - 1]
    return StallLook(
        clearance,
        int(look.collision.sum()),
        float(scores[~moving].max() - scores[moving].max()),
        bool(radius == 0),
        float(distance),
    )


class EndWatch(StallWatch):
    """A stall watch that also keeps :func:`checkpoint_hidden` of the state the last step was taken in, and
    the look-ahead where the longest stall began (:func:`stall_look`)."""

    def __init__(self, acting: Remembering) -> None:
        super().__init__()
        self.acting = acting
        self.look: StallLook | None = None
        self.longest_look: StallLook | None = None

    def started(self, env: CrowdNavEnv, observation: Observation) -> None:
        super().started(env, observation)
        self.before_end = checkpoint_hidden(env)
        self.look = self.longest_look = None

    def stepped(
        self, env: CrowdNavEnv, observation: Observation, reward: float, info: dict, done: bool
    ) -> None:
        super().stepped(env, observation, reward, info, done)
        if not done:
            self.before_end = checkpoint_hidden(env)
            if self.run == 1:
                self.look = stall_look(env, self.acting, observation)
        if self.run and self.run == self.longest:
            self.longest_look = self.look


def replay(
    data: DataSpec, config: SimConfig, model: Path, trials: Sequence[Trial], seed: int
) -> list[Replayed]:
    """Each (episode, crowd) of an evaluation with ``seed``, greedily again with ``model``, seen and
    scored as it was trained to."""
    config = load_model(model).observing(config)
    policy, env, out = load_greedy_policy(model), CrowdNavEnv(data.open(), config), []
    for episode_id, crowd in trials:
        acting = Remembering(policy)
        watch = EndWatch(acting)
        result = run_episode(env, acting, episode_id, episode_seed(episode_id, seed, crowd), watch)
        hit = acting.hit_look() if result.outcome == "collision" else None
        out.append(Replayed(result.outcome, watch.stall, watch.longest, watch.longest_hidden, result.hit,
                            watch.before_end, watch.longest_look, hit))  # fmt: skip
    return out


def _replay_part(
    data: DataSpec, config: SimConfig, model: Path, trials: Sequence[Trial], seed: int, part: int
) -> tuple[int, list[Replayed]]:
    return part, replay(data, config, model, trials, seed)


def replayed(
    data: DataSpec, config: SimConfig, model: Path, trials: Sequence[Trial], seed: int, backend: Backend
) -> list[Replayed]:
    """:func:`replay` on the backend's workers (every ``workers``-th trial each), in ``trials``' order."""
    step = max(1, min(backend.workers, len(trials)))
    runner = parallel(backend, step)
    out: list[Replayed] = list(range(len(trials)))  # type: ignore[arg-type]  # each filled below
    for part, results in runner((_replay_part, (data, config, model, trials[i::step], seed, i), {})
                                for i in range(step)):  # fmt: skip
        out[part::step] = results
    return out


def cause_of(replay: Replayed) -> str:
    """The one cause of :data:`CAUSES` a failed trial is put down to."""
    if replay.outcome == "collision":
        if replay.hit == "O":
            return CAUSES[0] if replay.hidden_at_end else CAUSES[1]
        return f"hit {HITS[replay.hit or 'A']}"
    if replay.cause == "wall":
        return CAUSES[5] if replay.hidden else CAUSES[6]
    if replay.cause == "checkpoint edge":
        return CAUSES[7]
    return CAUSES[8] if replay.cause == "open" else CAUSES[9]


def trials_of(results: Sequence[EpisodeResult]) -> list[Trial]:
    """Each result's (episode, crowd): evaluation results come in episode order, then crowd order."""
    seen: Counter[str] = Counter()
    trials = []
    for result in results:
        trials.append((result.episode_id, seen[result.episode_id]))
        seen[result.episode_id] += 1
    return trials


class Failure(NamedTuple):
    """A failed trial and why: its cause and its longest stall, in steps."""

    trial: Trial
    result: EpisodeResult
    cause: str
    stall_steps: int


def failures(
    data: DataSpec,
    config: SimConfig,
    model: Path,
    results: Sequence[EpisodeResult],
    seed: int,
    backend: Backend,
    kept: Path,
) -> list[Failure]:
    """The failed trials of ``model``'s ``results`` (an evaluation with ``seed`` under ``config``), each
    replayed and put down to its cause, kept in ``kept`` (JSON, by the model's sha256 and the trials) and
    read back from it after; a replay that ends otherwise than its record is refused."""
    failed = [(t, r) for t, r in zip(trials_of(results), results, strict=True) if r.outcome != "success"]
    key = {"model_sha256": file_sha256(model), "seed": seed, "trials": [list(t) for t, _ in failed]}
    held = json.loads(kept.read_text()) if kept.exists() else {}
    if {k: held.get(k) for k in key} == key:
        return [Failure(t, r, c, n) for (t, r), (c, n) in zip(failed, held["causes"], strict=True)]
    again = replayed(data, config, model, [t for t, _ in failed], seed, backend)
    for (trial, result), replay_ in zip(failed, again, strict=True):
        if (replay_.outcome, replay_.hit) != (result.outcome, result.hit):
            raise EvaluationError(
                f"{model.name} on {trial[0]}, crowd {trial[1]}: replayed to {replay_.outcome} "
                f"{replay_.hit or ''}, recorded {result.outcome} {result.hit or ''}: the evaluation was run "
                "with another config or seed"
            )
    found = [Failure(t, r, cause_of(p), p.length) for (t, r), p in zip(failed, again, strict=True)]
    write_json(kept, {**key, "causes": [[f.cause, f.stall_steps] for f in found]})
    return found


def cost(failure: Failure) -> float:
    """What a failure takes from WS: the success, and a collision's weight."""
    return 1.0 + WS_WEIGHTS.get(failure.result.hit or "", 0.0)


def worst(found: Sequence[Failure], teacher: Sequence[EpisodeResult], n: int = WORST) -> list[Failure]:
    """The ``n`` failures to look at first: on trials the ORCA robot (``teacher``, the same trials)
    succeeds in, the costliest (:func:`cost`), then the longest stall; one per cause while causes last, so
    that the pictures show different things."""
    won = {t for t, r in zip(trials_of(teacher), teacher, strict=True) if r.outcome == "success"}
    ranked = sorted(found, key=lambda f: (f.trial not in won, -cost(f), -f.stall_steps, f.trial))
    chosen: list[Failure] = []
    for failure in ranked:  # first one of each cause, in rank order
        if len(chosen) < n and failure.cause not in {c.cause for c in chosen}:
            chosen.append(failure)
    chosen += [f for f in ranked if f not in chosen][: n - len(chosen)]
    return sorted(chosen, key=ranked.index)


def cause_table(found: Mapping[str, Sequence[Failure]], trials: Mapping[str, int]) -> list[str]:
    """Markdown rows: per cause, each policy's failures of that cause and their share of its trials."""
    names = list(found)
    lines = ["| cause | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    counts = {name: Counter(f.cause for f in fails) for name, fails in found.items()}
    for cause in CAUSES:
        if any(counts[name][cause] for name in names):
            cells = [f"{counts[n][cause]} ({counts[n][cause] / max(1, trials[n]):.3f})" for n in names]
            lines.append(f"| {cause} | " + " | ".join(cells) + " |")
    totals = [f"{len(found[n])} of {trials[n]}" for n in names]
    lines.append("| failures | " + " | ".join(totals) + " |")
    return lines


def draw(
    data: DataSpec, config: SimConfig, model: Path, chosen: Sequence[Failure], seed: int, out: Path
) -> list[Path]:
    """Each chosen failure rendered again into ``out`` (the still that
    :func:`~hmp.evaluation.render.render_still` picks, as JPEG, named by rank, episode and crowd) with
    ``failures.json`` saying what each shows; pictures of an earlier choice are removed."""
    pictures = [out / f"{rank}-{f.trial[0].replace('/', '-')}-crowd{f.trial[1]}.jpg"
                for rank, f in enumerate(chosen, 1)]  # fmt: skip
    about = [
        {"picture": p.name, "episode": f.trial[0], "crowd": f.trial[1], "cause": f.cause,
         "outcome": f.result.outcome, "hit": f.result.hit, "stall_steps": f.stall_steps,
         "model_sha256": file_sha256(model)}
        for p, f in zip(pictures, chosen, strict=True)
    ]  # fmt: skip
    index = out / "failures.json"
    if index.exists() and json.loads(index.read_text()) == about and all(p.exists() for p in pictures):
        return pictures  # drawn already
    config = load_model(model).observing(config)
    env, policy = CrowdNavEnv(data.open(), config), load_greedy_policy(model)
    out.mkdir(parents=True, exist_ok=True)
    for picture, failure in zip(pictures, chosen, strict=True):
        episode, crowd = failure.trial
        rgb, _, _ = render_still(env, policy, episode, episode_seed(episode, seed, crowd))
        write_jpeg(picture, np.ascontiguousarray(rgb[..., ::-1]))  # OpenCV writes BGR
    for stale in set(out.glob("*.jpg")) - set(pictures):
        stale.unlink()
    write_json(index, about)
    return pictures
