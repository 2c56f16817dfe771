"""The 2^24-entry colour lookup table: nearest palette colour by Manhattan distance in RGB, under a threshold.

Built from the small L1 balls around the references (not by comparing 16.7 million colours with each), used
as one gather per image, and cached on disk under ``HMP_CACHE_DIR`` by the palette's digest and the
threshold. How the build and the gather work: docs/pipeline.md.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import cv2
import numpy as np

from pipeline.base import atomic, environment
from pipeline.semantics.palette import NO_CLASS, Palette

LUT_SIZE = 1 << 24


def _l1_ball(radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer offsets ``(n, 3)`` with ``|dr| + |dg| + |db| <= radius``, and their distances."""
    axis = np.arange(-radius, radius + 1)
    offsets = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    distance = np.abs(offsets).sum(1)
    keep = distance <= radius
    return offsets[keep], distance[keep]


def build_lut(palette: Palette, max_distance: int) -> np.ndarray:
    """The lookup table of ``palette``: ``lut[R<<16 | G<<8 | B]`` is a class id, UNDERNEATH or NO_CLASS."""
    if max_distance < 0:
        raise ValueError(f"max_distance must be >= 0, got {max_distance}")
    keys, dists, ref_ids = [], [], []
    tolerances = np.array([max_distance if r.tolerance is None else r.tolerance for r in palette.references])
    refs = np.array([r.rgb for r in palette.references], np.int64)
    values = np.array([r.value for r in palette.references], np.uint8)
    for radius in np.unique(tolerances):
        ids = np.flatnonzero(tolerances == radius)
        key, dist, ref_index = _ball_candidates(refs[ids], int(radius))
        keys.append(key)
        dists.append(dist)
        ref_ids.append(ids[ref_index])
    key, dist, ref_index = np.concatenate(keys), np.concatenate(dists), np.concatenate(ref_ids)
    # Nearest first, then earliest reference: the first row per key after this sort is the winner.
    order = np.lexsort((ref_index, dist, key))
    key, ref_index = key[order], ref_index[order]
    first = np.ones(len(key), bool)
    first[1:] = key[1:] != key[:-1]
    lut = np.full(LUT_SIZE, NO_CLASS, np.uint8)
    lut[key[first]] = values[ref_index[first]]
    return lut


def _ball_candidates(refs: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every colour within ``radius`` of each of ``refs``: its key, its distance, and which ref it is near."""
    offsets, distance = _l1_ball(radius)
    colours = refs[:, None, :] + offsets[None, :, :]  # (refs, ball, 3)
    inside = ((colours >= 0) & (colours <= 255)).all(-1)
    ref_index = np.broadcast_to(np.arange(len(refs))[:, None], inside.shape)[inside]
    dist = np.broadcast_to(distance[None, :], inside.shape)[inside]
    c = colours[inside]
    return (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2], dist, ref_index


def lut_path(palette: Palette, max_distance: int) -> Path:
    """Where the table of ``palette`` and ``max_distance`` is cached: ``<HMP_CACHE_DIR>/lut/``."""
    return environment.cache_dir() / "lut" / f"{palette.name}-{palette.digest()}-d{max_distance}.npy"


@cache
def palette_lut(palette: Palette, max_distance: int) -> np.ndarray:
    """The table for ``palette`` and ``max_distance``, from the disk cache or built (and cached) once."""
    path = lut_path(palette, max_distance)
    try:
        lut = np.load(path, mmap_mode=None, allow_pickle=False)
        if lut.shape == (LUT_SIZE,) and lut.dtype == np.uint8:
            return lut
    except (OSError, ValueError):
        pass  # absent or damaged: build it again
    lut = build_lut(palette, max_distance)
    with atomic.atomic_path(path, fsync=False) as tmp, open(tmp, "wb") as handle:
        np.save(handle, lut, allow_pickle=False)
    return lut


def colour_keys(bgr: np.ndarray) -> np.ndarray:
    """``R<<16 | G<<8 | B`` of every pixel of an OpenCV BGR image, as uint32 ``(h, w)``."""
    if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise ValueError(f"expected an (h, w, 3) uint8 BGR image, got {bgr.shape} {bgr.dtype}")
    bgra = cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA)
    keys = bgra.view(np.uint32)[..., 0]
    np.bitwise_and(keys, 0xFFFFFF, out=keys)
    return keys


def lookup(lut: np.ndarray, bgr: np.ndarray) -> np.ndarray:
    """The table's value for every pixel: one gather."""
    return lut[colour_keys(bgr)]
