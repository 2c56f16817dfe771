"""The entity types of the paper: adults (A), bicycles (B), children (C) and static obstacles (O).

One definition for the simulator, the reward, the network's one-hot input and the evaluation's per-type
rates. The one-hot order is the paper's: A, B, C, O.
"""

from __future__ import annotations

from enum import IntEnum


class EntityType(IntEnum):
    """An entity's type; the value is its index in the one-hot encoding."""

    ADULT = 0
    BICYCLE = 1
    CHILD = 2
    OBSTACLE = 3

    @property
    def letter(self) -> str:
        """The paper's letter: A, B, C or O."""
        return "ABCO"[self]


AGENT_TYPES = (EntityType.ADULT, EntityType.BICYCLE, EntityType.CHILD)
"""The moving entities, driven by ORCA."""
