"""The 15 semantic classes of the paper and the openstreetmap-carto colours that draw them.

Class ids are stable: they are stored in rasters (the tile server's ground truth, the classify stage's
output) and must never be renumbered. Colours are carto 5.7.0's compiled z20 values
(see ``shared/fixtures/carto/palette_facts.md``).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

from pipeline.base.errors import PipelineError

NO_CLASS = 255
"""Raster value for a pixel that no class claims."""

LAND_COLOUR = "#f2efe9"
"""carto's background where no land use is mapped."""


class SemanticClass(IntEnum):
    """The paper's 15 classes, in the paper's order; the value is the raster id."""

    RESIDENTIAL = 0
    GREENFIELD = 1
    INDUSTRIAL = 2
    SCHOOL_UNIVERSITY_HOSPITAL = 3
    ALLOTMENTS = 4
    PARKING = 5
    BROWNFIELD = 6
    PARK = 7
    FOREST = 8
    ROAD = 9
    COMMERCIAL = 10
    GRASS_MEADOW = 11
    SPORTS_PITCH = 12
    WATER = 13
    BUILDING = 14

    @property
    def label(self) -> str:
        """The name for people, as in the paper (``grass/meadow``): pictures, legends, recipes."""
        return _LABELS.get(self, self.name.lower().replace("_", " "))

    @property
    def key(self) -> str:
        """The name in data (``grass_meadow``): the shards' ``class_shares`` fields and every JSON of
        shares, spelt so that SQL, dataframes and struct fields take it as it is."""
        return self.name.lower()

    @classmethod
    def named(cls, name: str) -> SemanticClass | None:
        """The class of a label or a key, None if neither."""
        return next((c for c in cls if name in (c.label, c.key)), None)


_LABELS = {
    SemanticClass.SCHOOL_UNIVERSITY_HOSPITAL: "school/university/hospital",
    SemanticClass.GRASS_MEADOW: "grass/meadow",
}


@dataclass(frozen=True)
class CartoArea:
    """How carto 5.7.0 fills an area feature of one class at z20."""

    semantic_class: SemanticClass
    fill: str
    outline: str | None
    outline_width_px: float


CARTO_AREAS: dict[SemanticClass, CartoArea] = {
    c.semantic_class: c
    for c in (
        CartoArea(SemanticClass.RESIDENTIAL, "#e0dfdf", "#b9b9b9", 0.5),
        # landuse=greenfield is not drawn by carto; farmland is the nearest styled field.
        CartoArea(SemanticClass.GREENFIELD, "#eef0d5", "#c7c9ae", 0.5),
        CartoArea(SemanticClass.INDUSTRIAL, "#ebdbe8", "#c6b3c3", 0.5),
        CartoArea(SemanticClass.SCHOOL_UNIVERSITY_HOSPITAL, "#ffffe5", "#ffff32", 0.3),
        CartoArea(SemanticClass.ALLOTMENTS, "#c9e1bf", "#afc9a4", 0.5),
        CartoArea(SemanticClass.PARKING, "#eeeeee", "#a07070", 0.3),
        CartoArea(SemanticClass.BROWNFIELD, "#c7c7b4", None, 0.0),
        CartoArea(SemanticClass.PARK, "#c8facc", None, 0.0),
        CartoArea(SemanticClass.FOREST, "#add19e", None, 0.0),
        CartoArea(SemanticClass.ROAD, "#dddde8", "#808080", 1.0),
        CartoArea(SemanticClass.COMMERCIAL, "#f2dad9", "#d1b2b0", 0.5),
        CartoArea(SemanticClass.GRASS_MEADOW, "#cdebb0", None, 0.0),
        CartoArea(SemanticClass.SPORTS_PITCH, "#aae0cb", "#6aba9b", 0.5),
        CartoArea(SemanticClass.WATER, "#aad3df", None, 0.0),
        CartoArea(SemanticClass.BUILDING, "#d9d0c9", "#b9a99c", 0.75),
    )
}
"""Fill and outline of each class's areas (for roads: pedestrian/footway areas)."""


def hex_to_rgb(colour: str) -> tuple[int, int, int]:
    """``'#aad3df'`` -> ``(170, 211, 223)``."""
    value = colour.lstrip("#")
    if len(value) != 6:
        raise ValueError(f"expected a colour as #rrggbb, got {colour!r}")
    return int(value[0:2], 16), int(value[2:4], 16), int(value[4:6], 16)


@dataclass(frozen=True)
class CartoRoad:
    """How carto 5.7.0 draws one highway class as a line at z20 (``palette_facts.md`` §2).

    Widths are fixed pixels at z20, not carriageway widths. Paths (footway, cycleway, ...) have a dashed fill
    over a translucent white halo, which carto calls their casing; a classifier sees the halo blended with
    whatever lies below.
    """

    highway: str
    fill: str
    fill_width_px: float
    casing: str | None
    casing_width_px: float
    tunnel_fill: str | None = None
    casing_opacity: float = 1.0
    fill_opacity: float = 1.0


CARTO_ROADS: dict[str, CartoRoad] = {
    r.highway: r
    for r in (
        CartoRoad("motorway", "#e892a2", 31.0, "#dc2a67", 33.0, tunnel_fill="#f1bcc6"),
        CartoRoad("motorway_link", "#e892a2", 15.4, "#dc2a67", 17.0, tunnel_fill="#f1bcc6"),
        CartoRoad("trunk", "#f9b29c", 25.0, "#c84e2f", 27.0, tunnel_fill="#fcd7cc"),
        CartoRoad("trunk_link", "#f9b29c", 14.4, "#c84e2f", 16.0, tunnel_fill="#fcd7cc"),
        CartoRoad("primary", "#fcd6a4", 25.0, "#a06b00", 27.0, tunnel_fill="#feecd5"),
        CartoRoad("primary_link", "#fcd6a4", 14.4, "#a06b00", 16.0, tunnel_fill="#feecd5"),
        CartoRoad("secondary", "#f7fabf", 25.0, "#707d05", 27.0, tunnel_fill="#fafcd7"),
        CartoRoad("secondary_link", "#f7fabf", 14.4, "#707d05", 16.0, tunnel_fill="#fafcd7"),
        CartoRoad("tertiary", "#ffffff", 25.4, "#8f8f8f", 27.0),
        CartoRoad("tertiary_link", "#ffffff", 14.4, "#8f8f8f", 16.0),
        CartoRoad("residential", "#ffffff", 15.4, "#bbbbbb", 17.0, tunnel_fill="#f2f2f2"),
        CartoRoad("unclassified", "#ffffff", 15.4, "#bbbbbb", 17.0, tunnel_fill="#f2f2f2"),
        CartoRoad("living_street", "#ededed", 15.4, "#bbbbbb", 17.0, tunnel_fill="#f5f5f5"),
        CartoRoad("service", "#ffffff", 10.4, "#bbbbbb", 12.0, tunnel_fill="#f2f2f2"),
        # service=parking_aisle/drive-through/driveway: carto's "INT-minor" service roads.
        CartoRoad("service_minor", "#ffffff", 6.9, "#bbbbbb", 8.5, tunnel_fill="#f2f2f2"),
        CartoRoad("pedestrian", "#dddde8", 15.4, "#999999", 17.0),
        CartoRoad("road", "#dddddd", 9.4, "#bbbbbb", 11.0),
        CartoRoad("raceway", "#ffc0cb", 24.0, None, 0.0),
        CartoRoad("footway", "#fa8072", 1.6, "#ffffff", 3.6, casing_opacity=0.4),
        CartoRoad("path", "#fa8072", 1.6, "#ffffff", 3.6, casing_opacity=0.4),
        CartoRoad("steps", "#fa8072", 3.0, "#ffffff", 5.0, casing_opacity=0.4),
        CartoRoad("cycleway", "#0000ff", 1.3, "#ffffff", 3.3, casing_opacity=0.4),
        CartoRoad("bridleway", "#008000", 1.2, "#ffffff", 3.2, casing_opacity=0.4),
        CartoRoad("track", "#996600", 1.5, "#ffffff", 3.5, casing_opacity=0.4, fill_opacity=0.8),
        CartoRoad("platform", "#bbbbbb", 4.0, "#808080", 6.0),
    )
}
"""Fill and casing of each highway line class (all are the road class)."""

BRIDGE_CASING = "#000000"
"""carto's @bridge-casing: bridges get black casings instead of their class casing."""


@dataclass(frozen=True)
class CartoOtherArea:
    """An area colour carto draws that is none of the 15 classes, and the class a sidewalk robot treats it as.

    Whole areas are never left to the unclaimed-pixel rule: each gets a class here, on purpose.
    """

    feature: str
    fill: str
    treated_as: SemanticClass
    outline: str | None = None
    outline_width_px: float = 0.0


_C = SemanticClass
CARTO_OTHER_AREAS: dict[str, CartoOtherArea] = {
    a.feature: a
    for a in (
        # Low natural vegetation is not walkable pavement: like meadow (occupied by default).
        CartoOtherArea("heath", "#d6d99f", _C.GRASS_MEADOW),
        # Bushes are woody vegetation, the forest class's kin.
        CartoOtherArea("scrub", "#c8d7ab", _C.FOREST),
        # Green spaces with paths through them.
        CartoOtherArea("cemetery", "#aacbaf", _C.PARK),
        CartoOtherArea("leisure", "#dffce2", _C.PARK, "#0e9b19", 0.3),
        CartoOtherArea("stadium", "#dffce2", _C.PARK, "#3ced4a", 0.3),
        CartoOtherArea("campsite", "#def6c0", _C.PARK, "#4a8400", 0.3),
        CartoOtherArea("golf_course", "#def6c0", _C.PARK),
        CartoOtherArea("retail", "#ffd6d1", _C.COMMERCIAL, "#d99c95", 0.5),
        # Open, unbuilt land.
        CartoOtherArea("farmyard", "#f5dcba", _C.GREENFIELD, "#d1b48c", 0.5),
        CartoOtherArea("beach", "#fff1ba", _C.GREENFIELD),
        CartoOtherArea("sand", "#f5e9c6", _C.GREENFIELD),
        CartoOtherArea("bare_rock", "#eee5dc", _C.GREENFIELD),
        # Disturbed land.
        CartoOtherArea("landfill", "#b6b592", _C.BROWNFIELD),
        CartoOtherArea("quarry", "#c5c3c3", _C.BROWNFIELD, "#aca9a9", 0.5),
        CartoOtherArea("garages", "#dfddce", _C.PARKING),
        CartoOtherArea("rest_area", "#efc8c8", _C.PARKING),
        CartoOtherArea("religious", "#d0d0d0", _C.RESIDENTIAL, "#848484", 0.3),
        CartoOtherArea("orchard", "#aedfa3", _C.ALLOTMENTS),
        CartoOtherArea("power", "#e2cbde", _C.INDUSTRIAL, "#bba4b7", 0.5),
        CartoOtherArea("transportation_area", "#e9e7e2", _C.INDUSTRIAL, "#aa9255", 0.2),
        CartoOtherArea("apron", "#dadae0", _C.ROAD),
        # man_made=bridge areas: the deck carto draws over water, to drive and walk on.
        CartoOtherArea("bridge", "#b8b8b8", _C.ROAD),
        CartoOtherArea("police", "#f3e3dd", _C.SCHOOL_UNIVERSITY_HOSPITAL),
        CartoOtherArea("glacier", "#ddecec", _C.WATER, "#99ccff", 1.0),
    )
}
"""carto 5.7.0 area fills outside the 15 classes (``palette_facts.md`` §1 "Other area colours")."""


# --- Palettes: every colour a carto tile shows, and the class it stands for -------------------------------

UNDERNEATH = 254
"""Lookup value of an overlay colour (rails, symbols, tree trunks): the pixel takes the class of what lies
beneath it, found by the unclaimed-pixel rule, never the class of a fill that happens to look alike."""

CANOPY = ("#90c17b", 0.6)
"""natural=tree canopy colour and opacity (``palette_facts.md`` §3): its colour depends on what is below."""
HALO = ("#ffffff", 0.4)
"""The translucent white halo under footways, paths, cycleways and tracks."""

_PATTERN_COLOURS: tuple[tuple[str, SemanticClass, str], ...] = (
    # Unpaved pedestrian areas: a stipple instead of the flat #dddde8 (§3).
    *(
        (c, _C.ROAD, "unpaved surface stipple")
        for c in ("#e8e8f3", "#e6e6f1", "#e4e4ef", "#e2e2ed", "#e0e0eb")
    ),
    ("#8ab773", _C.GRASS_MEADOW, "garden plant_nursery dots"),
    ("#93b685", _C.FOREST, "forest leaf-type symbol core"),
    *((c, _C.FOREST, "scrub symbol") for c in ("#b0be93", "#b3c197", "#bac99d", "#c4d2a7")),
    ("#88b78e", _C.PARK, "cemetery symbol"),
)
"""Pattern and symbol colours measured in real carto renders (§4), each inside one fill."""

_OVERLAY_COLOURS: tuple[tuple[str, str], ...] = (
    ("#707070", "railway=rail"),
    ("#6e6e6e", "railway=tram"),
    ("#666666", "light rail, narrow gauge, funicular"),
    ("#777777", "monorail"),
    ("#6b8d5e", "tree trunk"),
    ("#4aa5fa", "wetland symbol"),
    ("#444444", "walls, fences"),
    ("#919191", "city wall"),
)
"""Lines and symbols drawn over areas that belong to no class of their own."""


BLEND_TOLERANCE = 2
"""Manhattan radius of an antialiasing-blend reference (blends are computed exactly, up to rounding)."""
BLEND_STEPS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
"""Coverages of a line over an area for which blend references are made."""


@dataclass(frozen=True)
class Reference:
    """One colour of a palette and what it means: a class id, or :data:`UNDERNEATH`."""

    rgb: tuple[int, int, int]
    value: int
    what: str
    tolerance: int | None = None
    """Manhattan radius within which this reference claims colours; None: the recipe's threshold."""


@dataclass(frozen=True)
class Palette:
    """The colours of one tile style version. Earlier references win ties, so exact fills come first."""

    name: str
    references: tuple[Reference, ...]

    def digest(self) -> str:
        """A hash of everything that decides a lookup table built from this palette."""
        import hashlib

        text = repr((self.name, [(r.rgb, r.value, r.tolerance) for r in self.references]))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def colours_of(self, semantic_class: SemanticClass, exact_only: bool = False) -> list[str]:
        """Reference colours of one class as ``#rrggbb``; ``exact_only`` leaves out the line-edge blends."""
        return [
            rgb_to_hex(r.rgb)
            for r in self.references
            if r.value == semantic_class and not (exact_only and r.tolerance is not None)
        ]


def rgb_to_hex(rgb: tuple[int, int, int]) -> str:
    """``(170, 211, 223)`` -> ``'#aad3df'``."""
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def composite(
    top: str | tuple[int, int, int], alpha: float, base: str | tuple[int, int, int]
) -> tuple[int, int, int]:
    """``top`` drawn at opacity (or coverage) ``alpha`` over ``base``, rounded like an 8-bit renderer."""
    t = hex_to_rgb(top) if isinstance(top, str) else top
    b = hex_to_rgb(base) if isinstance(base, str) else base
    r, g, bl = (int(alpha * tc + (1 - alpha) * bc + 0.5) for tc, bc in zip(t, b, strict=True))
    return r, g, bl


LAND_CLASS = SemanticClass.RESIDENTIAL
"""carto's background (#f2efe9, land with no land use mapped) is unmapped land a sidewalk robot may cross:
the pipeline treats it like residential land, the commonest free class around it."""


def _carto_palette(name: str, pitch_fill: str) -> Palette:
    """carto's colours at z20, in priority order (earlier wins a tie): area fills and the land background,
    road fills, outlines and casings, translucent composites over every area, patterns, overlays, and last
    the antialiased edges of lines over areas."""
    refs: list[Reference] = []

    def add(colour: str | tuple[int, int, int], value: int, what: str, tolerance: int | None = None) -> None:
        rgb = hex_to_rgb(colour) if isinstance(colour, str) else colour
        refs.append(Reference(rgb, int(value), what, tolerance))

    areas = dict(CARTO_AREAS)
    areas[_C.SPORTS_PITCH] = CartoArea(_C.SPORTS_PITCH, pitch_fill, "#6aba9b", 0.5)
    area_fills = [(a.fill, c) for c, a in areas.items()]
    area_fills.append(("#c4b6ab", _C.BUILDING))  # major buildings: stations, places of worship
    area_fills += [(a.fill, a.treated_as) for a in CARTO_OTHER_AREAS.values()]
    area_fills.append((LAND_COLOUR, LAND_CLASS))
    for colour, cls in area_fills:
        add(colour, cls, "area fill")
    for road in CARTO_ROADS.values():
        if road.fill_opacity == 1.0:
            add(road.fill, _C.ROAD, f"{road.highway} fill")
        if road.tunnel_fill:
            add(road.tunnel_fill, _C.ROAD, f"{road.highway} tunnel fill")
    outlines = [(a.outline, c) for c, a in areas.items() if a.outline]
    outlines.append(("#a48f7e", _C.BUILDING))
    outlines += [(a.outline, a.treated_as) for a in CARTO_OTHER_AREAS.values() if a.outline]
    for colour, cls in outlines:
        add(colour, cls, "area outline")
    # Lines drawn over areas: casings (a road's outermost line), path dashes, bridge casings; all road.
    line_colours = {
        road.casing for road in CARTO_ROADS.values() if road.casing and road.casing_opacity == 1.0
    }
    line_colours |= {road.fill for road in CARTO_ROADS.values() if road.casing_opacity < 1.0}
    line_colours |= {"#999999", BRIDGE_CASING}  # highway-area casing, bridges
    for colour in sorted(line_colours):
        add(colour, _C.ROAD, "road casing or path")

    # Translucent things take the class of what they are drawn over (§3): a canopy over a street is road.
    road_fills = [
        (r.fill, _C.ROAD) for r in CARTO_ROADS.values() if r.fill_opacity == 1.0 and r.casing_opacity == 1.0
    ]
    for colour, cls in area_fills + road_fills:
        add(composite(*CANOPY, colour), cls, f"tree canopy over {colour}")
        add(composite(*HALO, colour), cls, f"path halo over {colour}")
        add(composite("#996600", 0.8, colour), _C.ROAD, f"track over {colour}")
    for colour, cls, what in _PATTERN_COLOURS:
        add(colour, cls, what)
    for colour, what in _OVERLAY_COLOURS:
        add(colour, UNDERNEATH, what)

    # Antialiased edges of a line over an area: a pixel the line covers at least half of is the line's, as a
    # renderer with thresholded coverage draws it. A pixel it covers less is left to the unclaimed rule
    # (NO_CLASS), which finds the area around it: similar areas under a faint line (grass, park,
    # allotments) look alike, and their blends must not claim each other's colours.
    # Lines lie on areas or on the halos of paths that cross them.
    bases = [hex_to_rgb(c) for c, _ in area_fills] + [composite(*HALO, c) for c, _ in area_fills]
    lines = [(hex_to_rgb(c), int(_C.ROAD)) for c in sorted(line_colours)]
    lines += [(hex_to_rgb(c), UNDERNEATH) for c, _ in _OVERLAY_COLOURS]
    for line, line_value in lines:
        for base in bases:
            for coverage in BLEND_STEPS:
                value = line_value if coverage >= 0.5 else NO_CLASS
                what = f"{rgb_to_hex(line)} over {rgb_to_hex(base)} at {coverage:.0%}"
                add(composite(line, coverage, base), value, what, BLEND_TOLERANCE)
    return Palette(name, tuple(refs))


PALETTES: dict[str, Palette] = {
    # Debian bookworm's openstreetmap-carto, which the fixtures were rendered with.
    "carto-5.7.0": _carto_palette("carto-5.7.0", "#aae0cb"),
    # 5.8.0 changed the pitch colour (palette_facts.md).
    "carto-5.8.0": _carto_palette("carto-5.8.0", "#88e0be"),
}
DEFAULT_PALETTE = "carto-5.7.0"


def get_palette(name: str) -> Palette:
    """A palette by name, with a message listing the known ones."""
    if name not in PALETTES:
        raise PipelineError(f"unknown palette {name!r}; known palettes: {', '.join(PALETTES)}")
    return PALETTES[name]
