"""The palette and its lookup table: every carto colour is where it belongs, and the table is exactly the
nearest-reference rule it claims to be."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import pipeline.semantics.colour_table as colour_lut
from pipeline.base.errors import PipelineError
from pipeline.semantics.colour_table import colour_keys, lookup, palette_lut
from pipeline.semantics.palette import (
    CARTO_AREAS,
    CARTO_OTHER_AREAS,
    CARTO_ROADS,
    LAND_CLASS,
    LAND_COLOUR,
    NO_CLASS,
    PALETTES,
    UNDERNEATH,
    SemanticClass,
    composite,
    get_palette,
    hex_to_rgb,
)

PALETTE = PALETTES["carto-5.7.0"]
DISTANCE = 8


@pytest.fixture(scope="module")
def lut() -> np.ndarray:
    return palette_lut(PALETTE, DISTANCE)


def value_of(lut: np.ndarray, colour: str | tuple[int, int, int]) -> int:
    r, g, b = hex_to_rgb(colour) if isinstance(colour, str) else colour
    return int(lut[(r << 16) | (g << 8) | b])


def test_every_class_fill_is_its_class(lut: np.ndarray) -> None:
    for cls, area in CARTO_AREAS.items():
        assert value_of(lut, area.fill) == cls, cls.label


def test_other_carto_areas_get_their_explicit_class(lut: np.ndarray) -> None:
    assert value_of(lut, CARTO_OTHER_AREAS["heath"].fill) == SemanticClass.GRASS_MEADOW
    assert value_of(lut, CARTO_OTHER_AREAS["retail"].fill) == SemanticClass.COMMERCIAL
    for other in CARTO_OTHER_AREAS.values():
        assert value_of(lut, other.fill) == other.treated_as, other.feature


def test_the_land_background_is_free_unmapped_land(lut: np.ndarray) -> None:
    assert value_of(lut, LAND_COLOUR) == LAND_CLASS == SemanticClass.RESIDENTIAL


def test_every_highway_fill_is_road(lut: np.ndarray) -> None:
    for road in CARTO_ROADS.values():
        if road.fill_opacity == 1.0:
            assert value_of(lut, road.fill) == SemanticClass.ROAD, road.highway


def test_a_tree_canopy_over_a_street_is_road_not_grass(lut: np.ndarray) -> None:
    over_street = composite("#90c17b", 0.6, "#ffffff")
    over_park = composite("#90c17b", 0.6, CARTO_AREAS[SemanticClass.PARK].fill)
    assert value_of(lut, over_street) == SemanticClass.ROAD
    assert value_of(lut, over_park) == SemanticClass.PARK
    assert value_of(lut, "#b8d4a7") == LAND_CLASS  # canopy over land, measured (palette_facts §3)


def test_path_halos_take_the_class_beneath(lut: np.ndarray) -> None:
    assert value_of(lut, "#e1f3d0") == SemanticClass.GRASS_MEADOW  # halo over grass, measured
    assert value_of(lut, "#defce0") == SemanticClass.PARK


def test_rails_take_the_class_beneath_and_unknown_colours_are_unclaimed(lut: np.ndarray) -> None:
    assert value_of(lut, "#707070") == UNDERNEATH
    assert value_of(lut, "#ff00ff") == NO_CLASS


def test_pitch_colour_follows_the_carto_version() -> None:
    old, new = palette_lut(PALETTES["carto-5.7.0"], DISTANCE), palette_lut(PALETTES["carto-5.8.0"], DISTANCE)
    assert value_of(old, "#aae0cb") == value_of(new, "#88e0be") == SemanticClass.SPORTS_PITCH
    assert value_of(new, "#aae0cb") != SemanticClass.SPORTS_PITCH
    assert PALETTES["carto-5.7.0"].digest() != PALETTES["carto-5.8.0"].digest()


def test_unknown_palette_names_the_known_ones() -> None:
    with pytest.raises(PipelineError, match=r"known palettes: carto-5\.7\.0, carto-5\.8\.0"):
        get_palette("carto-4")


_REF_RGB = np.array([r.rgb for r in PALETTE.references], np.int64)
_REF_VAL = np.array([r.value for r in PALETTE.references])


def brute_force(colour: tuple[int, int, int], max_distance: int) -> int:
    """The rule as written: the nearest reference within its radius, the earliest among equals."""
    radius = np.array([max_distance if r.tolerance is None else r.tolerance for r in PALETTE.references])
    distance = np.abs(_REF_RGB - np.array(colour)).sum(1)
    candidates = np.flatnonzero(distance <= radius)
    if not len(candidates):
        return NO_CLASS
    return int(_REF_VAL[candidates[np.lexsort((candidates, distance[candidates]))[0]]])


near_palette = st.sampled_from([r.rgb for r in PALETTE.references]).flatmap(
    lambda rgb: st.tuples(*(st.integers(max(0, c - 10), min(255, c + 10)) for c in rgb))
)


@settings(max_examples=300, deadline=None)
@given(st.one_of(near_palette, st.tuples(*[st.integers(0, 255)] * 3)))
def test_lut_is_the_nearest_reference_rule(lut: np.ndarray, colour: tuple[int, int, int]) -> None:
    assert value_of(lut, colour) == brute_force(colour, DISTANCE)


@settings(max_examples=100, deadline=None)
@given(near_palette)
def test_a_zero_threshold_claims_fills_only_exactly(colour: tuple[int, int, int]) -> None:
    assert value_of(palette_lut(PALETTE, 0), colour) == brute_force(colour, 0)


def test_gather_reads_opencv_bgr_in_rgb_order(lut: np.ndarray) -> None:
    r, g, b = hex_to_rgb("#aad3df")
    image = np.zeros((2, 3, 3), np.uint8)
    image[:] = (b, g, r)
    assert (colour_keys(image) == (r << 16) | (g << 8) | b).all()
    assert (lookup(lut, image) == SemanticClass.WATER).all()


def test_the_table_is_cached_on_disk_and_rebuilt_if_damaged(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("HMP_CACHE_DIR", str(tmp_path))
    colour_lut.palette_lut.cache_clear()
    try:
        first = colour_lut.palette_lut(PALETTE, 3)
        (cached,) = (tmp_path / "lut").glob("*.npy")
        cached.write_bytes(b"damaged")
        colour_lut.palette_lut.cache_clear()
        again = colour_lut.palette_lut(PALETTE, 3)
        assert np.array_equal(first, again) and cached.stat().st_size > 1 << 24
    finally:
        colour_lut.palette_lut.cache_clear()


def test_the_default_recipe_claims_a_fill_s_colours_within_8_and_no_further() -> None:
    """The recipe's default threshold is 8 (Manhattan RGB): under it, a colour 1-8 from a class fill is
    that class, and one 9-16 from it that lies farther than 16 from every other reference is no class."""
    from pipeline.recipe.settings import ClassifySettings

    default = ClassifySettings().max_colour_distance
    assert default == 8
    table = palette_lut(PALETTE, default)
    references = np.array([r.rgb for r in PALETTE.references])
    tried = 0
    for cls, area in CARTO_AREAS.items():
        fill = np.array(hex_to_rgb(area.fill))
        for step in np.concatenate([np.eye(3, dtype=int), -np.eye(3, dtype=int)]):
            for distance in range(1, 17):
                colour = fill + distance * step
                if colour.min() < 0 or colour.max() > 255:
                    break
                others = np.abs(references - colour).sum(axis=1)
                others = others[np.any(references != fill, axis=1)]
                if distance <= default:
                    if others.min() > distance:  # the fill is the nearest reference: its class
                        assert value_of(table, tuple(colour)) == cls, (cls.label, distance)
                elif others.min() > 16:
                    assert value_of(table, tuple(colour)) == NO_CLASS, (cls.label, distance)
                    tried += 1
    assert tried >= 20


def test_a_palette_s_digest_changes_with_a_reference_s_tolerance() -> None:
    """The cached lookup table is keyed by the digest: a blend tolerance changed must not reuse it."""
    import dataclasses

    first = PALETTE.references[-1]
    assert first.tolerance is not None
    widened = dataclasses.replace(first, tolerance=first.tolerance + 1)
    other = dataclasses.replace(PALETTE, references=(*PALETTE.references[:-1], widened))
    assert other.digest() != PALETTE.digest()
