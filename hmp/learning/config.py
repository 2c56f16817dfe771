"""A run's config: the simulator's settings plus the ``[train]`` table (Algorithm 1's, the paper's defaults).

Kept apart from :mod:`hmp.learning.train` so that loading a config never imports torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from hmp.config_files import load_sections
from hmp.sim.config import SimConfig
from pipeline.base.tables import InvalidSetting

VARIANTS = ("sarl", "eb-cadrl", "hmp-drl")
"""The three value networks: SARL (no types, no checkpoints), EB-CADRL (types), HMP-DRL (both)."""
TEACHERS = ("path", "goal")
"""``[train] teacher``: the ORCA robot along the A* path or straight for the goal."""
RL_TARGETS = ("recomputed", "stored")
"""``[train] rl_targets``: TD targets from the target network when sampled, or stored when pushed."""
DEVICES = ("cpu", "cuda", "auto")
"""Where the networks may run (:func:`hmp.learning.device.resolve_device`)."""
RUNTIMES = ("torch", "onnxruntime")
"""What computes the look-ahead's values on a CPU (:func:`hmp.learning.inference.network_value`)."""
EXPLORATION = ("uniform", "safe")
"""How an exploring step draws its action (:func:`hmp.learning.policy.explore`)."""


@dataclass(frozen=True)
class TrainConfig:
    """Algorithm 1's settings; the paper's values where it gives them, CrowdNav's otherwise (marked)."""

    variant: str = "hmp-drl"
    """Which value network: sarl, eb-cadrl or hmp-drl."""
    batch_norm: bool = True
    """Batch norm in the network (the paper's code has it); off, training and acting see the same function
    (the learning diagnosis measured batch norm's two modes apart by more than the action signal)."""
    standardise_inputs: bool = False
    """Scale the network's inputs by the demonstrations' per-feature mean and deviation, fixed after
    imitation starts (chosen; not the paper's): without batch norm, raw inputs of hundreds of metres make
    SGD at il_lr = 0.01 diverge."""
    seed: int = 0
    """Seeds the network's initial weights, every episode's crowd and exploration, and batch sampling."""
    workers: int = 0
    """Processes collecting episodes in parallel (0: one per core)."""
    envs_per_worker: int = 1
    """Episodes a worker runs side by side in lockstep, their look-aheads valued in one forward pass
    (:mod:`hmp.sim.lockstep`; chosen): the same episodes as one at a time, in fewer, larger passes."""
    device: str = "cpu"
    """Where the networks run: ``cpu``, ``cuda`` or ``auto`` (CUDA where there is one;
    :mod:`hmp.learning.device`). Results on the CPU are the tested ones."""
    collect_runtime: str = "onnxruntime"
    """What values the look-ahead's candidates in training's own episodes on the CPU (V-learning's and
    DAgger's collection): ``onnxruntime`` (the same folded float32 network, half of torch's time per step;
    chosen) or ``torch``. Evaluation, the validations included, stays on torch: the two agree to ~1e-5, but
    that flips a near-tied argmax now and then, and a replay of a failure must end as its record did
    (bench/RESULTS.md, "onnxruntime")."""
    city_weighting: float = 0.0
    """Which train episodes imitation, DAgger and V-learning draw (with replacement): an episode of a city
    with n train episodes has weight n^−city_weighting, so 0 draws every episode alike (Algorithm 1 says
    no more than "randomly") and 1 every city alike (chosen; not the paper's): a split that is mostly one
    country's valleys otherwise trains on them mostly."""
    il_episodes: int = 3000
    """Imitation learning: ORCA-robot demonstrations on the train split."""
    il_epochs: int = 200
    """Imitation learning: passes over the demonstrations' (state, discounted return) pairs."""
    il_checkpoint_epochs: int = 10
    """Imitation epochs between resumable checkpoints (chosen)."""
    il_lr: float = 0.01
    """Imitation learning: SGD learning rate."""
    rank_weight: float = 0.0
    """Imitation learning: weight of the ranking loss beside the values' (chosen; 0, the paper's, fits the
    values alone): a cross-entropy that puts the teacher's action first among the look-ahead scores of
    the state it was taken in (:mod:`hmp.learning.choices` says why)."""
    rank_temperature: float = 0.01
    """The ranking loss's softmax temperature, in value units: scores a temperature apart differ by e in
    odds. Moving beats standing by ~0.015 in one step."""
    rank_states: int = 16
    """States of stored choices per SGD step, beside ``batch_size`` value examples."""
    rank_candidates: int = 16
    """Candidates ranked per state: the teacher's and this many − 1 others drawn at random (81: all)."""
    rank_stride: int = 2
    """Every this many steps of a demonstration, its state's choice is stored (neighbouring states differ
    little, and one choice costs ~7 kB)."""
    rl_rank_weight: float = 0.0
    """The ranking loss on the stored choices in every V-learning SGD step too (chosen; 0, the paper's):
    as DQfD keeps its large-margin loss on the demonstrations while it learns from its own episodes, so
    that the TD targets refine the imitated ranking instead of overwriting it."""
    dagger_rounds: int = 0
    """DAgger after imitation (chosen; 0, the paper's, has none): rounds in which the imitated network drives
    ``dagger_episodes`` train episodes greedily while the ORCA robot labels the states it reaches; their
    choices join the demonstrations' and ``dagger_epochs`` more epochs of imitation follow."""
    dagger_episodes: int = 100
    """Episodes per DAgger round."""
    dagger_epochs: int = 5
    """Imitation epochs after each DAgger round."""
    rl_rank_states: int = 0
    """States of stored choices per V-learning SGD step (0: ``rank_states``, as imitation's). The ranking
    loss's candidates are most of a V-learning step's work (48 states × 16 candidates beside 100 replay
    scenes: bench/round.py); fewer states estimate the same loss with more noise."""
    collect_while_learning: bool = False
    """V-learning's workers collect a round's episodes while the learner runs the SGD steps of the round
    before (chosen; off, Algorithm 1's order, collects with the weights just learned): the episodes are
    driven by weights one round older, and neither waits for the other. Needs two or more workers; the
    learner then runs on one thread."""
    rl_dagger_interval: int = 0
    """DAgger during V-learning too (chosen; 0, the paper's, has none): every this many V-learning
    episodes, the network as it is drives ``rl_dagger_episodes`` train episodes greedily and the ORCA robot
    labels the states it reaches, for the ranking loss at ``rl_rank_weight``. Why: the greedy policy's
    timeouts are stalls against walls where standing outscores every step by 0.04-3 (the learning
    diagnosis), states the ε-greedy episodes of the replay rarely stay in and imitation's DAgger, run on
    another policy, did not reach. Measured on HMP-DRL: no better (reports/README.md)."""
    rl_dagger_episodes: int = 16
    """Greedy episodes per V-learning DAgger round."""
    rl_episodes: int = 60000
    """Deep V-learning episodes after imitation (the paper's 60 000 with 3 000 of imitation)."""
    rl_return_steps: int = 1
    """Deep V-learning: rewards summed before a TD target bootstraps (1, the paper's; more is chosen): the
    target of s_t is Σ_(k<n) γ^k r_(t+k) + γ^n V̂(s_(t+n)), cut at the episode's end. Why: a step discounts
    by only 0.9925, so a one-step target lowers the value of standing still by 0.75 % per target sync, and
    the greedy policy's stalls (most of its timeouts) outlive V-learning's few dozen syncs; n
    steps lower it by 1 − γ^n per sync."""
    teacher: str = "path"
    """Who demonstrates (imitation) and labels choices (ranking, DAgger): ``path``, the ORCA robot along the
    A* path (HMP-DRL's, with its global path); ``goal``, the ORCA robot straight to the goal, as CrowdNav's
    imitation for SARL and EB-CADRL's (neither knows a global path): :func:`hmp.sim.controllers.teacher`."""
    timeout_terminal: bool = True
    """A timed-out episode's last step is terminal in replay, its target its reward alone (R_prox), as the
    look-ahead scores a timeout candidate and as the paper's reward (a terminal reward "for episode-ending
    events (goal reached, collision, or timeout)") and CrowdNav's and EB-CADRL's code (``value = reward``
    for the last state) have it. ``false``: a timeout truncates, and its last step bootstraps from the state
    after it (the departure the networks before 2026-12-24 were trained with)."""
    rl_targets: str = "recomputed"
    """Deep V-learning's TD targets: ``recomputed`` (chosen, DQN's) from the target network each time a row
    is sampled, every row bootstrapped; ``stored``, Algorithm 2's and CrowdNav's: ``value_t = r_t +
    γ·V̂(s_(t+1))`` computed once from the target network as the episode is pushed, and the demonstrations'
    rows keep their discounted returns (one-step targets only)."""
    rl_lr: float = 0.001
    """Deep V-learning: SGD learning rate."""
    momentum: float = 0.9
    """SGD momentum (CrowdNav's)."""
    clip_norm: float = 0.0
    """Every SGD step clips the gradient's norm to this (chosen; 0, the paper's, does not): the ranking
    loss's gradients scale with 1 / rank_temperature, and without it imitation with DAgger diverged."""
    gamma: float = 0.99
    """Discount per second at v_pref: a step is discounted by gamma^(Δt·v_pref)."""
    batch_size: int = 100
    """Transitions per SGD step."""
    episodes_per_round: int = 16
    """Episodes collected between optimisation rounds (spread over the workers)."""
    train_batches: int = 1600
    """SGD steps per round: 100 per episode, the paper's "batch size of 100 (for each episode)" as CrowdNav
    (``train_batches = 100`` after each one-episode round) and EB-CADRL (800 per 8-episode round in its
    ``train_50k_8x``) run it. ``configs/experiments/small.toml`` departs: 50 per 8 episodes (docs/learning.md,
    "Algorithm 1 against the paper")."""
    replay_capacity: int = 100_000
    """Transitions the replay memory holds (CrowdNav: 100 000); the oldest are dropped first."""
    target_update_episodes: int = 64
    """The target network takes the current weights every this many episodes (chosen)."""
    epsilon_start: float = 0.5
    """Exploration at the first RL episode."""
    epsilon_end: float = 0.05
    """Exploration after the decay."""
    epsilon_decay_episodes: int = 25000
    """ε falls linearly from start to end over these first RL episodes."""
    exploration: str = "uniform"
    """An exploring step's action: ``uniform`` over the 81 (the paper's), or ``safe``: uniform over those
    whose look-ahead step does not collide (chosen; :func:`hmp.learning.policy.explore` says why)."""
    validation_interval: int = 1024
    """RL episodes between validations on the val split."""
    validation_episodes: int = 500
    """Val-split episodes per validation (all of them if the split has fewer)."""
    checkpoint_interval: int = 256
    """RL episodes between resumable checkpoints (weights, optimiser, replay, RNG, counters)."""

    def __post_init__(self) -> None:
        self._check_algorithm()
        self._check_at_least_one()
        self._check_losses()
        self._check_schedule()
        self._check_device_discount_and_exploration()

    def _check_algorithm(self) -> None:
        """Which TD targets, teacher and network: known ones, that fit together."""
        if self.rl_targets not in RL_TARGETS:
            raise InvalidSetting(
                "rl_targets", f"must be one of {', '.join(RL_TARGETS)}, got {self.rl_targets!r}"
            )
        if self.rl_targets == "stored" and self.rl_return_steps != 1:
            raise InvalidSetting(
                "rl_targets", "stored targets are one-step (Algorithm 2): set rl_return_steps = 1"
            )
        if self.teacher not in TEACHERS:
            raise InvalidSetting("teacher", f"must be one of {', '.join(TEACHERS)}, got {self.teacher!r}")
        if self.variant not in VARIANTS:
            raise InvalidSetting("variant", f"must be one of {', '.join(VARIANTS)}, got {self.variant!r}")

    def _check_at_least_one(self) -> None:
        """The counts and intervals that must be at least 1."""
        positive = (
            "il_epochs",
            "il_checkpoint_epochs",
            "batch_size",
            "episodes_per_round",
            "replay_capacity",
            "validation_episodes",
            "rank_states",
            "rank_stride",
            "dagger_episodes",
            "dagger_epochs",
            "envs_per_worker",
            "rl_return_steps",
            "rl_dagger_episodes",
        )
        for name in (*positive, "target_update_episodes", "validation_interval", "checkpoint_interval"):
            if getattr(self, name) < 1:
                raise InvalidSetting(name, f"must be at least 1, got {getattr(self, name)}")

    def _check_losses(self) -> None:
        """The ranking loss and the gradient's clip: in range, and every source of the teacher's labels
        with a loss to train on them."""
        if not 2 <= self.rank_candidates <= 81:
            raise InvalidSetting("rank_candidates", f"must be in 2..81, got {self.rank_candidates}")
        for name in ("rank_weight", "rl_rank_weight", "clip_norm"):
            if getattr(self, name) < 0:
                raise InvalidSetting(name, f"must not be negative, got {getattr(self, name)}")
        if self.rl_rank_weight and not self.rank_weight:
            raise InvalidSetting("rl_rank_weight", "the choices it ranks are stored with rank_weight > 0")
        if self.dagger_rounds and not self.rank_weight:
            raise InvalidSetting(
                "dagger_rounds", "DAgger's labels train the ranking loss: set rank_weight > 0"
            )
        if self.rl_dagger_interval and not self.rl_rank_weight:
            raise InvalidSetting(
                "rl_dagger_interval", "its labels train V-learning's ranking loss: set rl_rank_weight > 0"
            )
        if self.rank_temperature <= 0:
            raise InvalidSetting("rank_temperature", f"must be positive, got {self.rank_temperature}")

    def _check_schedule(self) -> None:
        """The episode and step counts that may be 0 (0 skips what they count), but not both phases."""
        for name in ("il_episodes", "rl_episodes", "train_batches", "epsilon_decay_episodes", "workers",
                     "dagger_rounds", "rl_dagger_interval", "rl_rank_states"):  # fmt: skip
            if getattr(self, name) < 0:
                raise InvalidSetting(name, f"must not be negative, got {getattr(self, name)}")
        if self.il_episodes == 0 and self.rl_episodes == 0:
            raise InvalidSetting("rl_episodes", "0 with il_episodes = 0: the run would train nothing")
        if not 0 <= self.city_weighting <= 1:
            raise InvalidSetting("city_weighting", f"must be in [0, 1], got {self.city_weighting}")

    def _check_device_discount_and_exploration(self) -> None:
        """Where the networks run, γ, and how and how often V-learning explores."""
        if self.device not in DEVICES:
            raise InvalidSetting("device", f"must be one of {', '.join(DEVICES)}, got {self.device!r}")
        if self.collect_runtime not in RUNTIMES:
            raise InvalidSetting(
                "collect_runtime", f"must be one of {', '.join(RUNTIMES)}, got {self.collect_runtime!r}"
            )
        if self.exploration not in EXPLORATION:
            raise InvalidSetting(
                "exploration", f"must be one of {', '.join(EXPLORATION)}, got {self.exploration!r}"
            )
        if not 0 < self.gamma <= 1:
            raise InvalidSetting("gamma", f"must be in (0, 1], got {self.gamma}")
        if not 0 <= self.epsilon_end <= self.epsilon_start <= 1:
            raise InvalidSetting("epsilon_end", "need 0 <= epsilon_end <= epsilon_start <= 1")

    def epsilon(self, rl_episode: int) -> float:
        """ε of an RL episode (0-based): linear from start to end over the decay, then flat."""
        if self.epsilon_decay_episodes == 0:
            return self.epsilon_end
        fraction = min(rl_episode / self.epsilon_decay_episodes, 1.0)
        return self.epsilon_start + fraction * (self.epsilon_end - self.epsilon_start)


@dataclass(frozen=True)
class HmpConfig(SimConfig):
    """Everything a training run is set up with: the simulator's parts and ``train``."""

    train: TrainConfig = field(default_factory=TrainConfig)


def load_config(name: str | Path, overlay: str | Path | None = None) -> HmpConfig:
    """Load and check a run config (``configs/<name>.toml`` or a ``.toml`` path), with ``overlay``'s keys
    over it if given (a baseline's own reward and teacher over a protocol); every key is checked."""
    return load_sections(name, HmpConfig, overlay)
