"""Reading what ``torch.save`` wrote, as data only: tensors and plain values, never objects that run code.

Every ``.pt`` the project reads (a run's ``state.pt``, a saved model) goes through :func:`load_plain`:
``torch.load(weights_only=True)`` refuses any pickled global other than tensors and Python's plain types,
and whatever else a damaged or hostile file raises becomes one line naming the file.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import torch

from hmp.errors import HmpError


def refused_global(exc: pickle.UnpicklingError) -> str:
    """The line of torch's refusal that names what the file asked for (its message is a paragraph)."""
    lines = [line for line in str(exc).splitlines() if "GLOBAL" in line or "global" in line]
    return (lines[0] if lines else type(exc).__name__).strip().rstrip(".")[:200]


def load_plain(path: Path, what: str, error: type[HmpError]) -> dict[str, Any]:
    """The dict of tensors and plain values in ``path``; ``error`` with one line if it is not readable as
    ``what`` (a missing, empty, truncated or foreign file, or one holding objects that could run code)."""
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise error(
            f"{path}: not {what}: it holds objects other than tensors and plain values "
            f"({refused_global(exc)}), and loading those could run code; refused"
        ) from exc
    except FileNotFoundError as exc:
        raise error(f"{path}: no such file ({what} expected)") from exc
    except Exception as exc:  # any failure to parse foreign bytes is the same refusal
        reason = ": ".join(filter(None, (type(exc).__name__, str(exc).strip()))).splitlines()[0][:200]
        raise error(f"{path}: not {what} (empty, truncated or another format: {reason})") from exc
    if not isinstance(saved, dict):
        raise error(f"{path}: not {what} (it holds a {type(saved).__name__}, not a dict)")
    return saved
