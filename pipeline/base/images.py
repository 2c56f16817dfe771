"""PNG in and out for every stage: colour snapshots, class-id rasters and 1-bit occupancy grids.

Writes are atomic (:mod:`pipeline.base.atomic`); reads fail with a
:class:`~pipeline.base.errors.StageError` naming the file, so a missing or damaged input becomes a recorded
failure of that one item.

Occupancy grids follow the ROS map convention, black = occupied, white = free, stored as 1-bit PNG; in
memory they are boolean arrays, True = occupied.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.base import atomic
from pipeline.base.errors import StageError


def write_png(path: Path, image: np.ndarray, *, bilevel: bool = False) -> Path:
    """Encode ``image`` (BGR, or single-channel uint8) as PNG and write it atomically."""
    return _write_encoded(path, image, ".png", [cv2.IMWRITE_PNG_BILEVEL, 1] if bilevel else [])


def write_jpeg(path: Path, image: np.ndarray, quality: int = 85) -> Path:
    """Encode ``image`` (BGR) as JPEG and write it atomically: for pictures, where PNG is several times
    the bytes."""
    return _write_encoded(path, image, ".jpg", [cv2.IMWRITE_JPEG_QUALITY, quality])


def _write_encoded(path: Path, image: np.ndarray, extension: str, params: list[int]) -> Path:
    ok, data = cv2.imencode(extension, image, params)
    if not ok:
        raise StageError(f"{path}: OpenCV could not encode the image as {extension[1:].upper()}")
    atomic.write_bytes(path, data.tobytes())
    return path


def read_png(path: Path, *, colour: bool) -> np.ndarray:
    """A PNG as BGR (``colour``) or as its single 8-bit channel. Decoded from its bytes, so that a missing
    file is one error of ours, not OpenCV's warning on stderr before it."""
    try:
        data = np.frombuffer(path.read_bytes(), np.uint8)
    except OSError as exc:
        raise StageError(f"{path}: missing or not readable ({exc.strerror})") from exc
    image = cv2.imdecode(data, cv2.IMREAD_COLOR if colour else cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise StageError(f"{path}: not a readable PNG")
    if not colour and image.ndim != 2:
        raise StageError(f"{path}: expected a single-channel PNG, got shape {image.shape}")
    return image


def write_occupancy(path: Path, occupied: np.ndarray) -> Path:
    """Write a boolean occupancy grid as a 1-bit PNG (black = occupied)."""
    return write_png(path, np.where(occupied, 0, 255).astype(np.uint8), bilevel=True)


def read_occupancy(path: Path) -> np.ndarray:
    """Read a 1-bit occupancy PNG back as booleans (True = occupied)."""
    return read_png(path, colour=False) == 0


def read_json(path: Path) -> Any:
    """A stage's JSON sidecar."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise StageError(f"{path}: missing or not valid JSON ({exc})") from exc
