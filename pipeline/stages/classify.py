"""Stage ``classify``: snapshot colours -> one of the 15 class ids per cell of the recipe's metric grid.

Each colour goes through the palette's lookup table (:mod:`pipeline.semantics.colour_table`): a class
within the threshold, ``UNDERNEATH`` for known overlays (rails, symbols), ``NO_CLASS`` otherwise. **The
unclaimed rule**: such pixels take the class of the nearest claimed pixel, so an edge splits between its
two fills and a symbol takes the area beneath it. The raster is then resampled by nearest neighbour to
``snapshot.resolution_m`` (labels, never colours: blending makes colours no class has). The sidecar
reports the unclaimed and overlay shares, so a palette that does not fit a server shows at once.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.base import atomic
from pipeline.base.errors import ClassificationError
from pipeline.base.images import read_json, read_png, write_png
from pipeline.jobs.stage import Stage, StageContext
from pipeline.recipe import Recipe
from pipeline.semantics.colour_table import lookup, palette_lut
from pipeline.semantics.palette import NO_CLASS, UNDERNEATH, SemanticClass, get_palette
from pipeline.stages.fetch import FetchStage


@dataclass(frozen=True)
class Classification:
    """A classified image and how much of it the unclaimed rule had to decide."""

    classes: np.ndarray
    """``(h, w)`` uint8 class ids; every pixel has a class."""
    unclaimed_share: float
    """Pixels whose colour is within the threshold of no reference."""
    overlay_share: float
    """Pixels in known overlay colours (rails, symbols), which take the class beneath."""

    @property
    def resolved_share(self) -> float:
        """Pixels whose class the unclaimed rule decided."""
        return self.unclaimed_share + self.overlay_share

    def class_shares(self) -> dict[str, float]:
        """Share of the image per class key (all 15, zeros included)."""
        counts = np.bincount(self.classes.ravel(), minlength=len(SemanticClass))
        return {c.key: float(counts[c]) / self.classes.size for c in SemanticClass}

    def report(self) -> dict[str, object]:
        """The numbers a stage records and the CLI prints."""
        return {
            "class_shares": self.class_shares(),
            "unclaimed_share": self.unclaimed_share,
            "overlay_share": self.overlay_share,
            "resolved_share": self.resolved_share,
        }


def nearest_claimed(values: np.ndarray) -> np.ndarray:
    """Give every pixel whose value is not a class id the class of the nearest pixel that has one."""
    unclaimed = values >= len(SemanticClass)
    if not unclaimed.any():
        return values
    if unclaimed.all():
        raise ClassificationError("no pixel of the image has a palette colour: is it the right palette?")
    # Zero pixels of the input are the claimed ones; each gets its own label, which every other pixel copies.
    _, labels = cv2.distanceTransformWithLabels(
        unclaimed.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5, labelType=cv2.DIST_LABEL_PIXEL
    )
    class_of_label = np.zeros(int(labels.max()) + 1, np.uint8)
    class_of_label[labels[~unclaimed]] = values[~unclaimed]
    return class_of_label[labels]


def classify_image(bgr: np.ndarray, lut: np.ndarray) -> Classification:
    """Classify an OpenCV BGR map image with a palette lookup table."""
    values = lookup(lut, bgr)
    total = values.size
    unclaimed = int(np.count_nonzero(values == NO_CLASS)) / total
    overlay = int(np.count_nonzero(values == UNDERNEATH)) / total
    return Classification(nearest_claimed(values), unclaimed, overlay)


def resample_classes(classes: np.ndarray, size_px: int) -> np.ndarray:
    """Resample a class raster to ``size_px`` square by nearest neighbour (never blend labels).

    ``INTER_NEAREST_EXACT`` samples each output cell at its centre; plain ``INTER_NEAREST`` is shifted by
    half a source pixel.
    """
    return cv2.resize(classes, (size_px, size_px), interpolation=cv2.INTER_NEAREST_EXACT)


def grid_size_px(ground_size_m: float, resolution_m: float) -> int:
    """Cells per side of the metric grid of a snapshot."""
    return max(1, round(ground_size_m / resolution_m))


class ClassifyStage(Stage):
    """One item per snapshot: ``classify/<id>.png`` (uint8 class ids) and ``classify/<id>.json``."""

    name = "classify"
    upstream = (FetchStage.name,)

    def settings(self, recipe: Recipe) -> dict[str, Any]:
        palette = get_palette(recipe.tiles.palette)
        return {
            "palette": f"{palette.name}:{palette.digest()}",
            "max_colour_distance": recipe.classify.max_colour_distance,
            "resolution_m": recipe.snapshot.resolution_m,
        }

    def items(self, ctx: StageContext) -> dict[str, Any]:
        return dict.fromkeys(sorted(ctx.upstream_done[FetchStage.name]))

    def run_item(self, ctx: StageContext, env: Any, item: str, payload: Any) -> list[Path]:
        recipe = ctx.recipe
        fetched = ctx.stage_dir(FetchStage.name)
        snapshot = read_json(fetched / f"{item}.json")
        lut = palette_lut(get_palette(recipe.tiles.palette), recipe.classify.max_colour_distance)
        result = classify_image(read_png(fetched / f"{item}.png", colour=True), lut)
        cells = grid_size_px(snapshot["ground_size_m"], recipe.snapshot.resolution_m)
        out = ctx.stage_dir(self.name)
        raster = write_png(out / f"{item}.png", resample_classes(result.classes, cells))
        sidecar = {
            **{
                k: snapshot[k]
                for k in ("viewpoint", "center", "bbox_epsg3857", "bbox_wgs84", "ground_size_m")
            },
            "grid_size_px": [cells, cells],
            "resolution_m": snapshot["ground_size_m"] / cells,
            "palette": recipe.tiles.palette,
            **result.report(),
        }
        atomic.write_json(out / f"{item}.json", sidecar)
        return [raster, out / f"{item}.json"]
