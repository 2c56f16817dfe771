"""Classification on real openstreetmap-carto renders (direct and as served by renderd), and agreement with
the embedded renderer's exact class raster."""

from __future__ import annotations

import json
from functools import cache

import numpy as np
import pytest

from pipeline.base.images import read_png
from pipeline.recipe import load_recipe
from pipeline.recipe.settings import OccupancySettings
from pipeline.semantics.colour_table import palette_lut
from pipeline.semantics.palette import PALETTES, SemanticClass
from pipeline.stages.classify import Classification, classify_image, resample_classes
from pipeline.stages.occupancy import occupancy_grid
from pipeline.tileserver import FeatureStore, build_store, render_image, truth_raster
from pipeline.tileserver.extracts import resolve_extract
from tests.conftest import carto_fixture

C = SemanticClass
OCCUPIED = OccupancySettings().occupied_ids()
VARIANTS = ["", "noicons/", "served/"]  # direct Mapnik render, icons removed, stitched png256 tiles

# (city, snapshot) -> places seen in the image: (x, y) pixel and the class that is there.
KNOWN_POINTS = {
    ("helsinki", "z20_60.16745_24.94757"): [
        ((1003, 1055), C.PARK, "Esplanadi park lawn"),
        ((598, 185), C.BUILDING, "block north of the Esplanadi"),
        ((117, 1909), C.COMMERCIAL, "commercial land"),
    ],
    ("helsinki", "z20_60.16900_24.94000"): [
        ((1843, 1348), C.ROAD, "pedestrian square"),
        ((1643, 938), C.BUILDING, "city block"),
        ((539, 1730), C.COMMERCIAL, "commercial land"),
    ],
    ("helsinki", "z20_60.17150_24.94150"): [
        ((441, 1780), C.BUILDING, "railway station"),
        ((113, 1880), C.ROAD, "station platforms"),
        ((1707, 583), C.BROWNFIELD, "construction site"),
    ],
    ("helsinki", "z20_60.17500_24.94600"): [
        ((797, 499), C.BUILDING, "botanic garden glasshouse"),
        ((668, 1606), C.WATER, "garden pond"),
        ((809, 1225), C.ROAD, "unpaved pedestrian area (stippled)"),
        ((1124, 847), C.GRASS_MEADOW, "garden lawn"),
        ((774, 1892), C.PARK, "Kaisaniemi park"),
        ((1938, 1940), C.SPORTS_PITCH, "pitch"),
    ],
    ("kotka", "z20_60.52235_26.93506"): [
        ((677, 563), C.FOREST, "wood with leaf symbols"),
        ((202, 1587), C.GRASS_MEADOW, "meadow"),
        ((1915, 84), C.INDUSTRIAL, "industrial land"),
    ],
    ("kotka", "z20_60.52645_26.95121"): [((1259, 1259), C.GREENFIELD, "farmland")],
    ("kotka", "z20_60.52890_26.95700"): [((485, 181), C.RESIDENTIAL, "residential land")],
    ("kotka", "z20_60.53445_26.94195"): [
        ((787, 1676), C.RESIDENTIAL, "residential land"),
        ((1793, 1209), C.BUILDING, "apartment building"),
    ],
}

# Lower bounds of class shares, from palette_facts.md's exact-colour census of the same images.
MIN_SHARES = {
    ("helsinki", "z20_60.16745_24.94757"): {C.PARK: 0.28, C.BUILDING: 0.28},
    ("helsinki", "z20_60.16900_24.94000"): {C.BUILDING: 0.44, C.ROAD: 0.15},
    ("helsinki", "z20_60.17150_24.94150"): {C.BUILDING: 0.42, C.ROAD: 0.35},
    ("helsinki", "z20_60.17500_24.94600"): {C.GRASS_MEADOW: 0.69, C.PARK: 0.07, C.WATER: 0.009},
    ("kotka", "z20_60.52235_26.93506"): {C.FOREST: 0.65, C.GRASS_MEADOW: 0.08},
    ("kotka", "z20_60.52645_26.95121"): {C.GREENFIELD: 0.68},
    ("kotka", "z20_60.52890_26.95700"): {C.RESIDENTIAL: 0.90, C.ROAD: 0.045},
    ("kotka", "z20_60.53445_26.94195"): {C.RESIDENTIAL: 0.80, C.BUILDING: 0.13},
}


@cache
def lut() -> np.ndarray:
    return palette_lut(PALETTES["carto-5.7.0"], 8)


@cache
def classified(city: str, name: str, variant: str) -> Classification:
    return classify_image(read_png(carto_fixture(f"{city}/{variant}{name}.png"), colour=True), lut())


@cache
def store(city: str) -> FeatureStore:
    return build_store(resolve_extract(load_recipe(city)))


def fixture_bbox(city: str, name: str) -> tuple[float, float, float, float]:
    b = json.loads(carto_fixture(f"{city}/{name}.json").read_text())["bbox_epsg3857"]
    return b["minx"], b["miny"], b["maxx"], b["maxy"]


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize(("city", "name"), list(KNOWN_POINTS))
def test_known_places_land_in_their_class(city: str, name: str, variant: str) -> None:
    result = classified(city, name, variant)
    for (x, y), expected, what in KNOWN_POINTS[city, name]:
        assert result.classes[y, x] == expected, f"{what} at ({x}, {y}) is {C(result.classes[y, x]).label}"


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize(("city", "name"), list(MIN_SHARES))
def test_class_shares_and_unclaimed_share(city: str, name: str, variant: str) -> None:
    result = classified(city, name, variant)
    assert result.classes.max() < len(SemanticClass)  # after the rule every pixel has a class
    assert 0.0 < result.unclaimed_share < 0.035  # antialiasing, icons, patterns: a few percent at most
    shares = result.class_shares()
    for cls, minimum in MIN_SHARES[city, name].items():
        assert shares[cls.key] >= minimum, (cls.key, shares[cls.key])


def test_served_png256_tiles_give_the_class_shares_of_the_direct_render() -> None:
    """renderd quantises every tile to 256 colours; the flat fills survive, so the shares barely move.
    (Pixelwise the two differ along edges: the served mosaic sits on the tile grid, the direct render does
    not.)"""
    for city, name in KNOWN_POINTS:
        direct, served = (
            classified(city, name, "").class_shares(),
            classified(city, name, "served/").class_shares(),
        )
        assert max(abs(direct[k] - served[k]) for k in direct) < 0.01, name


def test_a_tree_canopy_over_a_street_is_not_grass() -> None:
    """Street trees along the Esplanadi's pavements: the canopy colour over pedestrian areas is road."""
    result = classified("helsinki", "z20_60.16900_24.94000", "")
    image = read_png(carto_fixture("helsinki/z20_60.16900_24.94000.png"), colour=True)
    canopy_over_pedestrian = (image == (0xA7, 0xCD, 0xB0)).all(-1) | (image == (0xA7, 0xCD, 0xB1)).all(-1)
    assert canopy_over_pedestrian.sum() > 500  # #b0cda7 (±1) in BGR
    labels = result.classes[canopy_over_pedestrian]
    assert (labels == C.ROAD).mean() > 0.95 and not (labels == C.GRASS_MEADOW).any()


@pytest.mark.parametrize("city", ["helsinki", "kotka"])
def test_embedded_renders_agree_with_their_ground_truth(city: str) -> None:
    """The classifier against the renderer's exact class raster of the same boxes: >= 99 % of pixels,
    >= 99.5 % of occupancy."""
    for _, name in (key for key in KNOWN_POINTS if key[0] == city):
        bbox = fixture_bbox(city, name)
        image = render_image(store(city), bbox, (2000, 2000))[..., 2::-1].copy()  # RGBA -> BGR
        truth = truth_raster(store(city), bbox, (2000, 2000))
        classes = classify_image(image, lut()).classes
        drawn = truth != 255
        assert (classes[drawn] == truth[drawn]).mean() >= 0.99, name
        assert (occupancy_grid(classes, OCCUPIED) == occupancy_grid(truth, OCCUPIED)).mean() >= 0.995, name


@pytest.mark.parametrize("variant", ["", "served/"])
def test_real_carto_occupancy_agrees_with_the_embedded_ground_truth(variant: str, capsys) -> None:
    """Measured: 99.6-100 % per snapshot; the rest are edges and carto's patterns (unpaved stipples over
    lawns, garden dots), which the embedded renderer does not draw."""
    for city, name in KNOWN_POINTS:
        truth = truth_raster(store(city), fixture_bbox(city, name), (2000, 2000))
        classes = classified(city, name, variant).classes
        agreement = (occupancy_grid(classes, OCCUPIED) == occupancy_grid(truth, OCCUPIED)).mean()
        with capsys.disabled():
            print(f"\n  occupancy agreement {city}/{variant}{name}: {100 * agreement:.2f} %", end="")
        assert agreement >= 0.99


def test_labels_are_resampled_without_new_labels() -> None:
    classes = classified("helsinki", "z20_60.17500_24.94600", "").classes
    small = resample_classes(classes, 1000)
    assert small.shape == (1000, 1000)
    assert set(np.unique(small)) <= set(np.unique(classes))
    assert small[500, 500] == classes[1000, 1000] or small[500, 500] == classes[1001, 1001]
