"""Where the networks run: the one place that names a CUDA device.

``[train] device`` and ``--device`` take ``cpu``, ``cuda`` or ``auto`` (CUDA where there is one, else the
CPU). The CPU is the default and the tested path; everything else moves tensors with ``.to(device)``.
"""

from __future__ import annotations

import os

import torch

from hmp.errors import DeviceError
from hmp.learning.config import DEVICES

CPU = torch.device("cpu")


def resolve_device(name: str) -> torch.device:
    """The device a setting names; ``auto`` is CUDA where PyTorch finds one, else the CPU."""
    if name not in DEVICES:
        raise DeviceError(f"device must be one of {', '.join(DEVICES)}, got {name!r}")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise DeviceError(
                "device 'cuda' asked for, but PyTorch finds no CUDA device here (try auto, cpu)"
            )
        # cuBLAS is deterministic only with a fixed workspace; set before its first use.
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    return torch.device(name)


def cpu_weights(net: torch.nn.Module) -> dict[str, torch.Tensor]:
    """``net``'s weights on the CPU, whatever its device: what checkpoints and collection workers take."""
    return {name: tensor.cpu() for name, tensor in net.state_dict().items()}
