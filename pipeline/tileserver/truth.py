"""Ground truth: the exact class-id raster of what the tile server draws for a box.

The truth paint of :mod:`.mapnik_style` draws the same layers, geometries, order and widths as the tiles, but
every symbolizer in the code colour of its class with antialiasing off, so each pixel is exactly one code
colour and decodes to one :class:`~pipeline.semantics.palette.SemanticClass` id, or ``NO_CLASS`` where the map
shows land, rail or a carto colour that is none of the 15 classes. A casing or outline belongs to the class it
surrounds.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pipeline.base.errors import TileServerError
from pipeline.semantics.palette import hex_to_rgb
from pipeline.tileserver.mapnik_style import TRUTH_COLOURS, Paint
from pipeline.tileserver.render import Bbox, render_image
from pipeline.tileserver.store import FeatureStore, build_store

_CODE_KEYS, _CODE_IDS = (
    np.array(values, dtype=np.int64)
    for values in zip(
        *sorted(
            ((r << 16) | (g << 8) | b, class_id)
            for class_id, (r, g, b) in ((k, hex_to_rgb(v)) for k, v in TRUTH_COLOURS.items())
        ),
        strict=True,
    )
)


def decode_truth(rgba: np.ndarray) -> np.ndarray:
    """Map a truth-paint render back to class ids; any colour that is not a code (a blend) is an error."""
    rgb = rgba[..., :3].astype(np.int64)
    keys = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
    index = np.clip(np.searchsorted(_CODE_KEYS, keys), 0, len(_CODE_KEYS) - 1)
    exact = _CODE_KEYS[index] == keys
    if not exact.all():
        bad = np.unique(keys[~exact])[:5]
        raise TileServerError(
            f"truth render has {int((~exact).sum())} pixels in colours that code no class "
            f"(antialiasing leaked?), e.g. {', '.join(f'#{k:06x}' for k in bad)}"
        )
    return _CODE_IDS[index].astype(np.uint8)


TRUTH_BYTES_PER_PX = 64
"""Peak memory of :func:`truth_raster` per pixel of its size (54-58 measured: Mapnik's RGBA image and its
copies, and :func:`decode_truth`'s int64 colour keys and indices), so a size's cost is known before work."""


def truth_bytes(size: tuple[int, int]) -> int:
    """Memory that :func:`truth_raster` at ``size = (width, height)`` takes at its peak, in bytes."""
    return size[0] * size[1] * TRUTH_BYTES_PER_PX


def truth_raster(
    source: FeatureStore | str | Path,
    bbox_3857: Bbox,
    size: tuple[int, int],
    cache_dir: str | Path | None = None,
) -> np.ndarray:
    """``(height, width)`` uint8 class ids of ``bbox_3857`` at ``size = (width, height)``.

    ``source`` is a built store or an ``.osm.pbf`` (its store is built or reused from ``cache_dir``).
    """
    store = source if isinstance(source, FeatureStore) else build_store(source, cache_dir)
    return decode_truth(render_image(store, bbox_3857, size, Paint.TRUTH))


def write_truth_png(path: str | Path, raster: np.ndarray) -> None:
    """Write class ids as a single-channel 8-bit PNG (lossless, so ids survive)."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), raster.astype(np.uint8)):
        raise TileServerError(f"{out}: cannot write the truth PNG")
