"""Every error ``hmp`` raises on purpose, under one base: a user can catch :class:`HmpError` alone."""

from __future__ import annotations


class HmpError(Exception):
    """Base of every error ``hmp`` raises on purpose."""


class ConfigError(HmpError):
    """An hmp run config is malformed; the message names the file, the key and what is allowed."""

    def __init__(self, path: str, key: str, message: str) -> None:
        self.path = path
        self.key = key
        super().__init__(f"{path}: [{key}] {message}")


class EnvError(HmpError):
    """The environment was asked for something it cannot do (an unknown episode, an empty split)."""


class ModelError(HmpError):
    """A model was asked for with an unknown variant or inputs of the wrong shape."""


class EvaluationError(HmpError):
    """An evaluation cannot run as asked (a bad policy name, an output folder of other settings)."""


class DiscountError(EvaluationError):
    """A saved network was asked to run at another time step or preferred speed than it was trained at: its
    values discount each step by γ^(Δt·v_pref) of its training's Δt and v_pref, and mean something else
    under others."""


class TrainError(HmpError):
    """A run cannot start or resume as asked (another dataset, another config, an empty split)."""


class DeviceError(HmpError):
    """A device was asked for that this machine does not have, or that is not one of cpu, cuda, auto."""


class ExportError(HmpError):
    """A network cannot leave the repository as asked (a baseline or an unknown name, an output that is not
    ``.onnx``), or a file given to the exported planner is not one that ``hmp export onnx`` wrote."""
