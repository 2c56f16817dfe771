"""Colour classification speed: the 2^24 lookup-table gather against a plain numpy broadcast and a copy.

All on one real 2000 x 2000 carto render (or a Helsinki snapshot from the embedded server when the shared
fixtures are absent), in one run, as ratios:

- broadcast: the straightforward approach, Manhattan distance from every pixel to every exact palette
  colour (fills, outlines, composites, patterns; no blends), argmin, in row chunks;
- lut: ``lookup`` — BGR -> BGRA, view as uint32, mask, one gather into the 16 MiB table;
- classify: ``lookup`` plus the unclaimed rule (distance transform with labels), the whole stage's work;
- copy: ``np.copyto`` of the image, the memory-bandwidth floor.

Usage: ``.venv/bin/python bench/classify.py [--repeat 5]``
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from pipeline.base.images import read_png
from pipeline.semantics.colour_table import lookup, palette_lut
from pipeline.semantics.palette import PALETTES
from pipeline.stages.classify import classify_image

FIXTURE = (
    Path(__file__).resolve().parent.parent.parent / "shared/fixtures/carto/helsinki/z20_60.16900_24.94000.png"
)
PALETTE = PALETTES["carto-5.7.0"]


def broadcast_classify(bgr: np.ndarray, rows_per_chunk: int = 16) -> np.ndarray:
    """Nearest exact palette colour by brute force (the reference the table must beat)."""
    refs = [r for r in PALETTE.references if r.tolerance is None]
    colours = np.array([r.rgb[::-1] for r in refs], np.int16)  # BGR order, like the image
    values = np.array([r.value for r in refs], np.uint8)
    out = np.empty(bgr.shape[:2], np.uint8)
    for top in range(0, bgr.shape[0], rows_per_chunk):
        chunk = bgr[top : top + rows_per_chunk].astype(np.int16)
        distance = np.abs(chunk[:, :, None, :] - colours[None, None]).sum(-1)
        out[top : top + rows_per_chunk] = values[distance.argmin(-1)]
    return out


def best_ms(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000 * min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    if FIXTURE.exists():
        image = read_png(FIXTURE, colour=True)
    else:  # a fresh clone without shared/: the first Helsinki snapshot, cropped to 2000 px
        image = read_png(Path("data/helsinki/fetch/r0000c0000.png"), colour=True)[:2000, :2000].copy()
    lut = palette_lut(PALETTE, 8)
    target = np.empty_like(image)
    n_exact = sum(r.tolerance is None for r in PALETTE.references)

    copy_ms = best_ms(lambda: np.copyto(target, image), args.repeat)
    lut_ms = best_ms(lambda: lookup(lut, image), args.repeat)
    classify_ms = best_ms(lambda: classify_image(image, lut), args.repeat)
    broadcast_ms = best_ms(lambda: broadcast_classify(image), 1)

    print(f"image {image.shape[1]}x{image.shape[0]}; broadcast over {n_exact} exact palette colours")
    print(f"{'method':<12}{'ms':>10}{'x copy':>10}{'broadcast / method':>20}")
    for name, ms in (
        ("copy", copy_ms),
        ("lut", lut_ms),
        ("classify", classify_ms),
        ("broadcast", broadcast_ms),
    ):
        print(f"{name:<12}{ms:>10.1f}{ms / copy_ms:>10.1f}{broadcast_ms / ms:>20.1f}")


if __name__ == "__main__":
    main()
