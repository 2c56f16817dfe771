"""The simulator's settings: one dataclass per part (crowd, robot, checkpoints, reward), the paper's defaults.

These are the ``[crowd]``, ``[robot]``, ``[checkpoints]`` and ``[reward]`` tables of a run config; an empty
table is the paper's set-up. What an evaluation's results depend on is this less the checkpoint view and
the scoring reward that each saved network brings (:attr:`SimConfig.task`).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, TypeVar

from hmp.errors import ConfigError, DiscountError
from hmp.sim.checkpoints import VIEW, CheckpointConfig
from hmp.sim.crowd import CrowdConfig
from hmp.sim.reward import SCORING, RewardConfig
from hmp.sim.robot import RobotConfig

S = TypeVar("S", bound="SimConfig")


@dataclass(frozen=True)
class Discount:
    """γ and the step it discounts: a step of Δt at the robot's preferred speed is discounted by
    γ^(Δt·v_pref), the paper's and CrowdNav's time-and-speed scaling. A value network learns its values
    under one Δt and v_pref, so it carries them beside its γ and runs under no other."""

    gamma: float
    """Discount per second at v_pref (``[train] gamma``)."""
    dt_s: float
    """The time step it discounts over (``[crowd] dt_s``)."""
    v_pref_m_s: float
    """The robot's preferred speed it discounts at (``[robot] v_pref_m_s``)."""

    @property
    def per_step(self) -> float:
        """γ^(Δt·v_pref): the discount of one step."""
        return float(self.gamma ** (self.dt_s * self.v_pref_m_s))

    def refuse_another_step(self, config: SimConfig, network: str = "the network") -> None:
        """One line naming both steps if ``config`` steps with another Δt or v_pref than this discount's."""
        asked = (config.crowd.dt_s, config.robot.v_pref_m_s)
        if asked != (self.dt_s, self.v_pref_m_s):
            raise DiscountError(
                f"{network} was trained with Δt = {self.dt_s} s and v_pref = {self.v_pref_m_s} m/s, not "
                f"the Δt = {asked[0]} s and v_pref = {asked[1]} m/s asked for (its values discount each step "
                "by γ^(Δt·v_pref) of its training): set [crowd] dt_s and [robot] v_pref_m_s to its training's"
            )


@dataclass(frozen=True)
class SimConfig:
    """Everything a simulated episode is set up with."""

    crowd: CrowdConfig = field(default_factory=CrowdConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    checkpoints: CheckpointConfig = field(default_factory=CheckpointConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)

    def as_json(self) -> dict[str, Any]:
        """The config as plain JSON values: what run and evaluation folders record."""
        return json.loads(json.dumps(asdict(self)))

    @property
    def simulation(self) -> dict[str, Any]:
        """The simulator's part alone, as JSON values (a subclass's other parts left out): what an
        evaluation's results depend on."""
        every = self.as_json()
        return {f.name: every[f.name] for f in fields(SimConfig)}

    @property
    def task(self) -> dict[str, Any]:
        """:attr:`simulation` less the checkpoint view and the scoring reward (:func:`task_of`): what an
        evaluation's records depend on."""
        return task_of(self.simulation)

    def discount(self, gamma: float) -> Discount:
        """``gamma`` over this config's step: its time step and the robot's preferred speed."""
        return Discount(gamma, self.crowd.dt_s, self.robot.v_pref_m_s)


def without_view(simulation: dict[str, Any]) -> dict[str, Any]:
    """A :attr:`SimConfig.simulation` without the checkpoint view (:data:`~hmp.sim.checkpoints.VIEW`): what
    a network that reads no checkpoints trains alike under."""
    shown = simulation.get("checkpoints", {})
    return {**simulation, "checkpoints": {k: v for k, v in shown.items() if k not in VIEW}}


def task_of(simulation: dict[str, Any]) -> dict[str, Any]:
    """A :attr:`SimConfig.simulation` without the checkpoint view and the reward's scoring terms
    (:data:`~hmp.sim.reward.SCORING`): every saved network is shown its checkpoints as it was trained to see
    them and scores its look-ahead with its training's reward, and the baselines read neither, so no record
    depends on the view or the scoring an evaluation's config names."""
    scored = simulation.get("reward", {})
    return {**without_view(simulation), "reward": {k: v for k, v in scored.items() if k not in SCORING}}


AGENTS_PER_SPAWN = {12: 4, 3: 1}
"""The paper's two scenarios by agents per spawn: 4 + 4 + 4 and 1 + 1 + 1 of each type."""


def with_agents_per_spawn(config: S, agents: int) -> S:
    """The config with one of the paper's crowd scenarios (12 or 3 agents per spawn)."""
    if agents not in AGENTS_PER_SPAWN:
        raise ConfigError("--agents", "agents", f"the paper's scenarios are {sorted(AGENTS_PER_SPAWN)}")
    each = AGENTS_PER_SPAWN[agents]
    crowd = replace(config.crowd, adults_per_spawn=each, bicycles_per_spawn=each, children_per_spawn=each)
    return replace(config, crowd=crowd)
