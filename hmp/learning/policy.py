"""The value-based policy of Algorithm 2: one-step look-ahead over the 81 actions, ε-greedy.

    a_t = argmax_a  R(s_t, a) + γ^(Δt·v_pref) · V(s_{t+Δt}^a)

with the next joint state of every action from :meth:`hmp.sim.env.CrowdNavEnv.lookahead` (the crowd predicted
once at constant velocity) and all 81 values from one batched forward pass. A candidate whose step would
end the episode (success, collision, timeout) has no future: its score is its reward alone, as its
training target is. With probability ε a random action is taken instead (exploration): uniform over the
81, as in the paper, or uniform over those whose look-ahead step does not collide (:func:`explore`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from hmp.learning.config import EXPLORATION
from hmp.learning.inference import CandidateValues
from hmp.learning.threads import start_episode_worker
from hmp.sim.config import Discount
from hmp.sim.env import CrowdNavEnv, Lookahead
from hmp.sim.lockstep import BatchedValue

ValueFunction = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``(robot (81, d), entities (81, n, 11)) -> (81,)`` values of the candidates' next states."""


def explore(env: CrowdNavEnv, rng: np.random.Generator, exploration: str = "uniform") -> int:
    """A random action: uniform over all of them, or (``"safe"``) over those whose look-ahead step does not
    end in a collision, all of them if every one does.

    Why "safe": an episode here is 250–700 steps, so even at ε = 0.02 it takes a dozen random steps, and
    one of them next to a wall ends it; the collected episodes then collide far more often than the greedy
    policy does, and V-learning learns the values of that policy instead (bench/exploration.py)."""
    if exploration not in EXPLORATION:
        raise ValueError(f"exploration must be one of {', '.join(EXPLORATION)}, got {exploration!r}")
    if exploration == "safe":
        safe = np.flatnonzero(~env.lookahead().collision)
        if len(safe):
            return int(safe[rng.integers(len(safe))])
    return int(rng.integers(len(env.actions)))


class ValuePolicy:
    """Look-ahead policy over a value function, discounting as it was trained to (and refusing an env of
    another step: :meth:`~hmp.sim.config.Discount.refuse_another_step`); ε-greedy with its own generator."""

    def __init__(
        self,
        value: ValueFunction,
        discount: Discount,
        epsilon: float = 0.0,
        rng: np.random.Generator | None = None,
        exploration: str = "uniform",
    ):
        self.value = value
        self.discount = discount
        self.epsilon = epsilon
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.exploration = exploration

    def act(self, env: CrowdNavEnv) -> int:
        if self.epsilon > 0 and self.rng.random() < self.epsilon:
            return explore(env, self.rng, self.exploration)
        return int(np.argmax(self.scores(env)))

    def lockstep(self) -> tuple[ValuePolicy, BatchedValue] | None:
        """This greedy network policy for lockstep episodes to share (:mod:`hmp.sim.lockstep`), with the
        batches its values go through; None where it explores (its generator is its episode's own)."""
        if self.epsilon or not isinstance(self.value, CandidateValues):
            return None
        batched = BatchedValue(self.value, start_episode_worker)
        return ValuePolicy(batched, self.discount, exploration=self.exploration), batched

    def scores(self, env: CrowdNavEnv) -> np.ndarray:
        """``(81,)`` R(s, a) + γ^(Δt·v_pref)·V(s'_a), V left out where the step ends the episode."""
        return self.scored(env)[0]

    def scored(self, env: CrowdNavEnv) -> tuple[np.ndarray, Lookahead]:
        """:meth:`scores` and the look-ahead they were computed from (what each step hits, for diagnoses)."""
        self.discount.refuse_another_step(env.config)
        look = env.lookahead()
        future, live = np.zeros(len(look.reward)), ~look.done
        if live.any():  # an ended step has no future: only the others' values are computed
            future[live] = self.value(look.robot[live], look.entities[live])
        return look.reward + self.discount.per_step * future, look
