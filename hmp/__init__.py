"""HMP-DRL: crowd simulation, training and evaluation on the pipeline's frozen shards.

Importing ``hmp`` registers the simulator with Gymnasium as :data:`ENV_ID`, so that
``gymnasium.make("hmp/CityCrowd-v0", data=..., split=...)`` (after ``import hmp``, or as
``gymnasium.make("hmp:hmp/CityCrowd-v0", ...)``) gives an environment over a city's shards to any agent loop
(:func:`hmp.learning.city_crowd.make_city_crowd`).
"""

from __future__ import annotations

ENV_ID = "hmp/CityCrowd-v0"
"""The simulator's Gymnasium id."""


def _register_env() -> None:
    """Register :data:`ENV_ID` by name only: the entry point is imported on the first ``make``, so importing
    ``hmp`` stays cheap, and an install without the simulator (a robot running the exported ONNX planner,
    numpy and onnxruntime alone) imports ``hmp`` without Gymnasium."""
    try:
        from gymnasium.envs.registration import register, registry
    except ImportError:
        return
    if ENV_ID not in registry:
        register(id=ENV_ID, entry_point="hmp.learning.city_crowd:make_city_crowd")


_register_env()
