"""The Mapnik style, generated from the carto data in :mod:`.features`: one description, two paints.

:func:`carto_layers` lists what is drawn, in openstreetmap-carto's layer order (the sea, landcover,
water, buildings, tunnels, barriers, road casings, highway areas, road fills, bridges: roads are drawn above
buildings, as in carto), with every width in z20 pixels. :func:`style_xml` writes that description either in
carto's colours (the tiles) or in the *truth* paint, where every symbolizer takes the code colour of the
class it belongs to, opacity 1, and antialiasing off (``gamma-method="threshold"``), so the truth raster has
exactly the geometry, order and widths of the tiles; translucent overlays (path halos) are left out of it,
since the class beneath them shows through. Below z20 widths are scaled by ``2^(z-20)`` through
Mapnik's ``scale_factor`` (:mod:`.render`). There are no text or shield symbolizers: the map is label-free
by construction.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from enum import Enum
from functools import cache
from xml.sax.saxutils import quoteattr

from pipeline.semantics.palette import (
    BRIDGE_CASING,
    CARTO_ROADS,
    LAND_COLOUR,
    NO_CLASS,
    CartoRoad,
    SemanticClass,
)
from pipeline.tileserver import features
from pipeline.tileserver.features import AreaPaint

BUFFER_PX = 128
"""Pixels rendered around a tile or metatile, as carto's stack does, so lines crossing edges join up."""


class Paint(Enum):
    """Which colours a style is written in."""

    CARTO = "carto"
    TRUTH = "truth"


def _truth_code(index: int) -> str:
    """A distinct code colour per class id (index 15 is NO_CLASS); no code is a blend of two others."""
    return f"#{16 * index + 8:02x}{index * index:02x}{255 - 16 * index:02x}"


TRUTH_COLOURS: dict[int, str] = {
    **{int(c): _truth_code(int(c)) for c in SemanticClass},
    NO_CLASS: _truth_code(len(SemanticClass)),
}
"""Class id (or NO_CLASS) -> the colour that stands for it in the truth paint."""


@dataclass(frozen=True)
class Fill:
    """A PolygonSymbolizer; ``gamma`` < 1 closes the hairline seams between adjacent areas, as carto does."""

    colour: str
    semantic_class: SemanticClass | None
    gamma: float = 1.0


@dataclass(frozen=True)
class Stroke:
    """A LineSymbolizer, ``width_px`` at z20."""

    colour: str
    width_px: float
    semantic_class: SemanticClass | None
    opacity: float = 1.0
    dasharray: tuple[float, ...] = ()
    cap: str = "round"
    join: str = "round"


Symbolizer = Fill | Stroke


@dataclass(frozen=True)
class Rule:
    """Features matching ``filter`` (a Mapnik expression) get ``symbolizers``, in order."""

    filter: str
    symbolizers: tuple[Symbolizer, ...]


@dataclass(frozen=True)
class Layer:
    """A Mapnik layer: one store table, drawn by each of ``styles`` in turn (all casings, then all fills)."""

    name: str
    table: str
    styles: tuple[tuple[Rule, ...], ...]


# --- carto's drawing, as data -------------------------------------------------------------------------------


def _kind_is(kind: str) -> str:
    return f"([kind] = '{kind}')"


def _area_rules(paints: dict[str, AreaPaint], gamma: float) -> tuple[Rule, ...]:
    rules = []
    for kind, paint in paints.items():
        symbolizers: list[Symbolizer] = [Fill(paint.fill, paint.semantic_class, gamma)]
        if paint.outline is not None:
            symbolizers.append(
                Stroke(paint.outline, paint.outline_width_px, paint.semantic_class, cap="butt", join="miter")
            )
        rules.append(Rule(_kind_is(kind), tuple(symbolizers)))
    return tuple(rules)


def _highway_area_casing() -> tuple[Rule, ...]:
    return tuple(
        Rule(_kind_is(kind), (Stroke(p.outline, p.outline_width_px, p.semantic_class),))
        for kind, p in features.HIGHWAY_AREA_PAINT.items()
        if p.outline is not None
    )


def _highway_area_fill() -> tuple[Rule, ...]:
    return tuple(
        Rule(_kind_is(kind), (Fill(p.fill, p.semantic_class),))
        for kind, p in features.HIGHWAY_AREA_PAINT.items()
    )


def _is_path(road: CartoRoad) -> bool:
    """Paths are thin dashed lines over a translucent halo instead of a fill over a casing."""
    return road.casing_opacity < 1.0


_PATH_DASHES: dict[str, dict[str, tuple[float, ...]]] = {
    # carto 5.7.0 at z17+: paved paths are evenly dashed, unknown surfaces irregularly, unpaved dotted.
    "footway": {"paved": (3, 3), "": (1, 4, 2, 3), "unpaved": (1, 4)},
    "path": {"paved": (3, 3), "": (1, 4, 2, 3), "unpaved": (1, 4)},
    "cycleway": {"paved": (3, 3), "": (1, 4, 2, 3), "unpaved": (1, 4)},
    "steps": {"": (2, 1)},
    "bridleway": {"": (4, 2)},
    "track": {"": (5, 4, 2, 4)},
}

_ROAD = SemanticClass.ROAD


_BUTT_CAPPED_PATHS = frozenset({"steps", "bridleway"})
"""carto gives these no line-cap (butt), so their short dashes stay apart; other paths have round caps."""

_TUNNEL_CASING = "#808080"
"""carto's @tunnel-casing (grey), dashed around paths in tunnels."""


def _path_rules(highway: str, road: CartoRoad, structure: str) -> list[Rule]:
    """Halo, then dashes; bridges add a black casing, tunnels a dashed grey one, around an opaque halo."""
    assert road.casing is not None
    if structure == "bridge":
        below: tuple[Stroke, ...] = (
            Stroke(BRIDGE_CASING, road.casing_width_px + 1.0, _ROAD, cap="butt"),
            Stroke(road.casing, road.casing_width_px, _ROAD, cap="butt"),
        )
    elif structure == "tunnel":
        below = (
            Stroke(_TUNNEL_CASING, road.casing_width_px + 2.0, _ROAD, dasharray=(4, 2), cap="butt"),
            Stroke(road.casing, road.casing_width_px, _ROAD, cap="butt"),
        )
    else:
        below = (Stroke(road.casing, road.casing_width_px, _ROAD, opacity=road.casing_opacity),)
    cap = "butt" if highway in _BUTT_CAPPED_PATHS else "round"
    rules = []
    for surface, dashes in _PATH_DASHES[highway].items():
        dash = Stroke(road.fill, road.fill_width_px, _ROAD, road.fill_opacity, dashes, cap=cap)
        condition = _kind_is(f"highway_{highway}")
        if len(_PATH_DASHES[highway]) > 1:
            condition += f" and ([surface] = '{surface}')"
        rules.append(Rule(condition, (*below, dash)))
    return rules


def _road_casing_rules(structure: str) -> tuple[Rule, ...]:
    rules = []
    for highway, road in CARTO_ROADS.items():
        if _is_path(road) or road.casing is None:
            continue
        colour = BRIDGE_CASING if structure == "bridge" else road.casing
        dashes = (4.0, 2.0) if structure == "tunnel" else ()
        cap = "butt" if structure else "round"
        stroke = Stroke(colour, road.casing_width_px, _ROAD, dasharray=dashes, cap=cap)
        rules.append(Rule(_kind_is(f"highway_{highway}"), (stroke,)))
    return tuple(rules)


def _road_fill_rules(structure: str) -> tuple[Rule, ...]:
    rules: list[Rule] = []
    for highway, road in CARTO_ROADS.items():
        if _is_path(road):
            rules.extend(_path_rules(highway, road, structure))
            continue
        colour = road.tunnel_fill if structure == "tunnel" and road.tunnel_fill else road.fill
        rules.append(Rule(_kind_is(f"highway_{highway}"), (Stroke(colour, road.fill_width_px, _ROAD),)))
    for kind, rail in features.RAILWAY_PAINT.items():
        dashes = (5.0, 3.0) if structure == "tunnel" else ()
        symbolizers: list[Symbolizer] = [
            Stroke(rail.colour, rail.width_px, None, dasharray=dashes, cap="butt")
        ]
        if rail.dash_width_px and structure != "tunnel":
            symbolizers.append(
                Stroke("#ffffff", rail.dash_width_px, None, dasharray=(0, 8, 8, 1), cap="butt")
            )
        rules.append(Rule(_kind_is(kind), tuple(symbolizers)))
    return tuple(rules)


def _waterway_rules(casing: bool) -> tuple[Rule, ...]:
    water = SemanticClass.WATER
    colour = features.WATER_AREA_PAINT["natural_water"].fill
    rules = []
    for kind, paint in features.WATERWAY_PAINT.items():
        if casing:
            if paint.casing_width_px:
                rules.append(Rule(_kind_is(kind), (Stroke("#ffffff", paint.casing_width_px, water),)))
            continue
        rules.append(
            Rule(
                f"{_kind_is(kind)} and ([structure] = 'tunnel')",
                (Stroke(colour, paint.width_px, water, dasharray=(4, 2), cap="butt"),),
            )
        )
        rules.append(Rule(_kind_is(kind), (Stroke(colour, paint.width_px, water),)))
    return tuple(rules)


def _barrier_rules() -> tuple[Rule, ...]:
    rules = []
    for kind, paint in features.BARRIER_PAINT.items():
        symbolizers = [Stroke(paint.colour, paint.width_px, paint.semantic_class)]
        if paint.core_colour is not None:
            symbolizers.append(Stroke(paint.core_colour, 0.4, paint.semantic_class))
        rules.append(Rule(_kind_is(kind), tuple(symbolizers)))
    return tuple(rules)


def carto_layers() -> tuple[Layer, ...]:
    """Everything the map draws, bottom to top, in openstreetmap-carto 5.7.0's layer order."""
    return (
        Layer("ocean", "water_polygons", (_area_rules(features.OCEAN_PAINT, gamma=1.0),)),
        Layer("landcover", "landcover", (_area_rules(features.LANDCOVER_PAINT, gamma=0.3),)),
        Layer("water-lines-casing", "water_lines", (_waterway_rules(casing=True),)),
        Layer("water-areas", "water_areas", (_area_rules(features.WATER_AREA_PAINT, gamma=0.6),)),
        Layer("water-lines", "water_lines", (_waterway_rules(casing=False),)),
        Layer("bridge", "bridge_areas", (_area_rules(features.BRIDGE_AREA_PAINT, gamma=1.0),)),
        Layer("buildings", "buildings", (_area_rules(features.BUILDING_PAINT, gamma=1.0),)),
        Layer("tunnels", "tunnels", (_road_casing_rules("tunnel"), _road_fill_rules("tunnel"))),
        Layer("line-barriers", "barriers", (_barrier_rules(),)),
        Layer("highway-area-casing", "highway_areas", (_highway_area_casing(),)),
        Layer("roads-casing", "roads", (_road_casing_rules(""),)),
        Layer("highway-area-fill", "highway_areas", (_highway_area_fill(),)),
        Layer("roads-fill", "roads", (_road_fill_rules(""),)),
        Layer("bridges", "bridges", (_road_casing_rules("bridge"), _road_fill_rules("bridge"))),
    )


# --- writing Mapnik XML -------------------------------------------------------------------------------------


def _class_colour(semantic_class: SemanticClass | None) -> str:
    return TRUTH_COLOURS[NO_CLASS if semantic_class is None else int(semantic_class)]


def _attrs(**values: object) -> str:
    return " ".join(f"{k.replace('_', '-')}={quoteattr(str(v))}" for k, v in values.items())


TRANSLUCENT_OPACITY = 0.5
"""Symbolizers this translucent claim no pixels in the truth paint: what they are drawn over shows through."""


def _symbolizer_xml(symbolizer: Symbolizer, paint: Paint) -> str:
    truth = paint is Paint.TRUTH
    if truth and isinstance(symbolizer, Stroke) and symbolizer.opacity <= TRANSLUCENT_OPACITY:
        return ""  # a translucent overlay (a path's white halo) shows the class beneath it
    colour = _class_colour(symbolizer.semantic_class) if truth else symbolizer.colour
    if isinstance(symbolizer, Fill):
        gamma = {"gamma": 0.5, "gamma_method": "threshold"} if truth else {"gamma": symbolizer.gamma}
        return f"<PolygonSymbolizer {_attrs(fill=colour, **gamma)}/>"
    values: dict[str, object] = {
        "stroke": colour,
        "stroke_width": symbolizer.width_px,
        "stroke_linecap": symbolizer.cap,
        "stroke_linejoin": symbolizer.join,
    }
    if symbolizer.opacity != 1.0 and not truth:
        values["stroke_opacity"] = symbolizer.opacity
    if symbolizer.dasharray:
        values["stroke_dasharray"] = ",".join(f"{d:g}" for d in symbolizer.dasharray)
    if truth:
        values.update(stroke_gamma=0.5, stroke_gamma_method="threshold")
    return f"<LineSymbolizer {_attrs(**values)}/>"


def _datasource_xml(db_path: str, table: str, extent: tuple[float, float, float, float]) -> str:
    params = {
        "type": "sqlite",
        "file": db_path,
        "table": table,
        "geometry_field": "geom",
        "key_field": "id",
        "wkb_format": "generic",
        # The R-tree idx_<table>_geom is built with the store; never let Mapnik write one beside it.
        "use_spatial_index": "true",
        "auto_index": "false",
        "extent": ",".join(repr(v) for v in extent),
    }
    body = "".join(f"<Parameter name={quoteattr(k)}>{v}</Parameter>" for k, v in params.items())
    return f"<Datasource>{body}</Datasource>"


def style_xml(
    db_path: str, extent_3857: tuple[float, float, float, float], paint: Paint = Paint.CARTO
) -> str:
    """The Mapnik XML of :func:`carto_layers` over the store at ``db_path``, in ``paint``."""
    background = TRUTH_COLOURS[NO_CLASS] if paint is Paint.TRUTH else LAND_COLOUR
    parts = [
        '<?xml version="1.0" encoding="utf-8"?>',
        f"<Map {_attrs(srs='epsg:3857', background_color=background, buffer_size=BUFFER_PX)}>",
    ]
    layers = []
    for layer in carto_layers():
        names = []
        for i, rules in enumerate(layer.styles):
            name = f"{layer.name}-{i}"
            names.append(name)
            parts.append(f'<Style name="{name}" filter-mode="first">')
            for rule in rules:
                body = "".join(_symbolizer_xml(s, paint) for s in rule.symbolizers)
                parts.append(f"<Rule><Filter>{_escape(rule.filter)}</Filter>{body}</Rule>")
            parts.append("</Style>")
        style_names = "".join(f"<StyleName>{n}</StyleName>" for n in names)
        layers.append(
            f'<Layer name="{layer.name}" srs="epsg:3857">{style_names}'
            f"{_datasource_xml(db_path, layer.table, extent_3857)}</Layer>"
        )
    parts.extend(layers)
    parts.append("</Map>")
    return "\n".join(parts)


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


@cache
def style_hash() -> str:
    """A digest of the drawing (both paints, without the store's path): the tile cache is keyed by it."""
    digest = hashlib.sha256()
    for paint in Paint:
        digest.update(style_xml("<store>", (0.0, 0.0, 0.0, 0.0), paint).encode())
    return digest.hexdigest()


RENDER_VERSION = 1
"""Bump when rendering changes outside the XML (the width scaling, the PNG encoding): tiles are redrawn."""

STYLE_ID = f"carto-5.7.0-nolabels-{style_hash()[:16]}-r{RENDER_VERSION}"
"""Names what the tiles look like, for tile caches here and elsewhere (changes whenever the drawing does)."""
