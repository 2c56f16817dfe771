"""carto's feature catalogue: which OSM tags make which carto feature, and how carto paints each one.

openstreetmap-carto resolves every polygon and line to one ``feature`` string in SQL (for example
``landuse_residential`` or ``highway_service``) and styles by that string. The same resolution is done here in
Python, once, when the extract is loaded (:mod:`.store`); the style (:mod:`.mapnik_style`) then only matches
on the stored ``kind``. Colours come from :mod:`pipeline.semantics.palette`, so that the renderer and the
classifier read the same numbers. Each area kind names the semantic class whose carto colour it is drawn in,
or for carto colours outside the 15 classes the class the palette treats them as; that is what the
ground-truth raster records.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from pipeline.semantics.palette import CARTO_AREAS, CARTO_OTHER_AREAS, CARTO_ROADS, SemanticClass

Tags = Mapping[str, str]


@dataclass(frozen=True)
class AreaPaint:
    """How one area kind is filled and outlined at z20, and the class it is drawn as (None: no class)."""

    fill: str
    outline: str | None
    outline_width_px: float
    semantic_class: SemanticClass | None


@dataclass(frozen=True)
class WaterwayPaint:
    """A waterway line: a white casing drawn under the water areas, and the blue line drawn above them."""

    width_px: float
    casing_width_px: float


def _of_class(semantic_class: SemanticClass) -> AreaPaint:
    area = CARTO_AREAS[semantic_class]
    return AreaPaint(area.fill, area.outline, area.outline_width_px, semantic_class)


def _other(name: str) -> AreaPaint:
    """An area outside the 15 classes: drawn in its carto colour, recorded as the class it is treated as."""
    area = CARTO_OTHER_AREAS[name]
    return AreaPaint(area.fill, area.outline, area.outline_width_px, area.treated_as)


def _values(words: str) -> frozenset[str]:
    return frozenset(words.split())


def _kinds(paint: AreaPaint, *kinds: str) -> dict[str, AreaPaint]:
    return dict.fromkeys(kinds, paint)


_C = SemanticClass
_PITCH = _of_class(_C.SPORTS_PITCH)
_WATER = _of_class(_C.WATER)
_INDUSTRIAL = _of_class(_C.INDUSTRIAL)

LANDCOVER_PAINT: dict[str, AreaPaint] = {
    **_kinds(_of_class(_C.RESIDENTIAL), "landuse_residential"),
    # greenfield is not drawn by carto 5.7.0; farmland is its proxy (palette_facts §1).
    **_kinds(_of_class(_C.GREENFIELD), "landuse_farmland", "landuse_greenhouse_horticulture"),
    **_kinds(_INDUSTRIAL, "landuse_industrial", "man_made_wastewater_plant", "man_made_water_works"),
    # carto outlines landuse=railway only when named, and railway=station areas never.
    **_kinds(AreaPaint(_INDUSTRIAL.fill, None, 0.0, _C.INDUSTRIAL), "landuse_railway", "railway_station"),
    **_kinds(
        _of_class(_C.SCHOOL_UNIVERSITY_HOSPITAL),
        "amenity_school",
        "amenity_college",
        "amenity_university",
        "amenity_hospital",
        "amenity_clinic",
        "amenity_kindergarten",
    ),
    **_kinds(_of_class(_C.ALLOTMENTS), "landuse_allotments"),
    **_kinds(
        _of_class(_C.PARKING),
        "amenity_parking",
        "amenity_bicycle_parking",
        "amenity_motorcycle_parking",
        "amenity_taxi",
    ),
    **_kinds(_of_class(_C.BROWNFIELD), "landuse_brownfield", "landuse_construction"),
    **_kinds(_of_class(_C.PARK), "leisure_park"),
    **_kinds(_of_class(_C.FOREST), "landuse_forest", "natural_wood", "wetland_swamp"),
    **_kinds(_of_class(_C.COMMERCIAL), "landuse_commercial"),
    **_kinds(
        _of_class(_C.GRASS_MEADOW),
        "landuse_grass",
        "landuse_meadow",
        "natural_grassland",
        "landuse_village_green",
        "leisure_garden",
        "landuse_flowerbed",
        "wetland_wet_meadow",
        "wetland_fen",
        "wetland_marsh",
        "wetland_saltmarsh",
        "wetland_reedbed",
    ),
    **_kinds(_PITCH, "leisure_pitch", "leisure_track"),
    # Swimming pools are filled with the water colour, so the water class is what a reader of the map sees.
    "leisure_swimming_pool": AreaPaint(_WATER.fill, "#4ab9d9", 0.5, _C.WATER),
    **_kinds(_WATER, "landuse_salt_pond"),
    **_kinds(_other("heath"), "natural_heath", "wetland_bog", "wetland_string_bog"),
    **_kinds(_other("scrub"), "natural_scrub", "wetland_mangrove"),
    **_kinds(_other("cemetery"), "landuse_cemetery", "amenity_grave_yard"),
    **_kinds(_other("leisure"), "landuse_recreation_ground", "leisure_playground", "leisure_fitness_station"),
    "leisure_dog_park": AreaPaint(_other("leisure").fill, None, 0.0, _other("leisure").semantic_class),
    **_kinds(_other("stadium"), "leisure_sports_centre", "leisure_stadium", "leisure_water_park"),
    **_kinds(_other("retail"), "landuse_retail", "shop_mall", "amenity_marketplace"),
    **_kinds(_other("farmyard"), "landuse_farmyard"),
    **_kinds(_other("landfill"), "landuse_landfill"),
    **_kinds(_other("garages"), "landuse_garages"),
    **_kinds(_other("religious"), "amenity_place_of_worship", "landuse_religious"),
    **_kinds(_other("beach"), "natural_beach", "natural_shoal"),
    **_kinds(_other("sand"), "natural_sand"),
    **_kinds(_other("bare_rock"), "natural_bare_rock", "natural_scree", "natural_shingle"),
    **_kinds(_other("orchard"), "landuse_orchard", "landuse_vineyard", "landuse_plant_nursery"),
    **_kinds(_other("campsite"), "tourism_camp_site", "tourism_caravan_site", "tourism_picnic_site"),
    **_kinds(_other("golf_course"), "leisure_golf_course", "leisure_miniature_golf"),
    **_kinds(_other("quarry"), "landuse_quarry"),
    **_kinds(_other("power"), "power_plant", "power_generator", "power_substation"),
    **_kinds(_other("apron"), "aeroway_apron"),
    **_kinds(
        _other("transportation_area"), "aeroway_aerodrome", "amenity_ferry_terminal", "amenity_bus_station"
    ),
    **_kinds(_other("rest_area"), "highway_services", "highway_rest_area"),
    **_kinds(_other("police"), "amenity_police", "amenity_fire_station"),
    "leisure_ice_rink": _other("glacier"),
}
"""carto's ``#landcover`` layer: fill, outline and class of every feature it paints."""

WATER_AREA_PAINT: dict[str, AreaPaint] = {
    **_kinds(
        _WATER, "natural_water", "landuse_reservoir", "landuse_basin", "waterway_riverbank", "waterway_dock"
    ),
    "natural_glacier": _other("glacier"),
}
"""carto's ``#water-areas`` (drawn above landcover)."""

OCEAN_PAINT: dict[str, AreaPaint] = {"ocean": AreaPaint(_WATER.fill, None, 0.0, _C.WATER)}
"""carto's ``#ocean``: the sea (``water_polygons``, here made from the extract's coastline), in the water
colour with no outline, drawn first, below landcover."""

BRIDGE_AREA_PAINT: dict[str, AreaPaint] = {"man_made_bridge": _other("bridge")}
"""carto's ``#bridge``: ``man_made=bridge`` areas, drawn above water and below buildings (a deck over the
sea is road, not water)."""

BUILDING_PAINT: dict[str, AreaPaint] = {
    "building": _of_class(_C.BUILDING),
    "building_major": AreaPaint("#c4b6ab", "#a48f7e", CARTO_AREAS[_C.BUILDING].outline_width_px, _C.BUILDING),
}
"""carto's ``#buildings``: ordinary buildings and the darker major ones (stations, places of worship)."""

_PEDESTRIAN_AREA = _of_class(_C.ROAD)
HIGHWAY_AREA_PAINT: dict[str, AreaPaint] = {
    **_kinds(_PEDESTRIAN_AREA, "highway_pedestrian", "highway_footway", "highway_cycleway", "highway_path"),
    **_kinds(
        AreaPaint("#ffffff", "#999999", 1.0, _C.ROAD),
        "highway_residential",
        "highway_unclassified",
        "highway_service",
    ),
    "highway_living_street": AreaPaint(CARTO_ROADS["living_street"].fill, "#999999", 1.0, _C.ROAD),
    "highway_platform": AreaPaint(CARTO_ROADS["platform"].fill, "#808080", 1.0, _C.ROAD),
}
"""carto's ``#highway-area-casing`` / ``#highway-area-fill``: squares and platforms mapped as areas."""

WATERWAY_PAINT: dict[str, WaterwayPaint] = {
    "waterway_river": WaterwayPaint(12.0, 0.0),
    "waterway_canal": WaterwayPaint(12.0, 0.0),
    "waterway_stream": WaterwayPaint(3.0, 3.5),
    "waterway_ditch": WaterwayPaint(2.0, 2.5),
    "waterway_drain": WaterwayPaint(2.0, 2.5),
}
"""carto's ``#water-lines`` at z18+ and ``#water-lines-casing`` (streams, ditches and drains only)."""


@dataclass(frozen=True)
class RailPaint:
    """A railway line: a solid line, optionally with white dashes on top (main-line rail)."""

    colour: str
    width_px: float
    dash_width_px: float = 0.0


RAILWAY_PAINT: dict[str, RailPaint] = {
    "railway_rail": RailPaint("#707070", 4.0, 2.0),
    "railway_tram": RailPaint("#6e6e6e", 2.0),
    "railway_light_rail": RailPaint("#666666", 3.0),
    "railway_subway": RailPaint("#999999", 3.0),
    "railway_narrow_gauge": RailPaint("#666666", 2.0),
    "railway_preserved": RailPaint("#999999", 3.0),
    "railway_funicular": RailPaint("#666666", 3.0),
    "railway_monorail": RailPaint("#777777", 3.0),
    "railway_miniature": RailPaint("#999999", 1.2),
}
"""carto's railway lines at z18+; none of them is one of the 15 classes."""


@dataclass(frozen=True)
class BarrierPaint:
    """A barrier line (carto's ``#barriers``): hedges in the forest colour, walls and fences in dark grey."""

    colour: str
    width_px: float
    semantic_class: SemanticClass | None
    core_colour: str | None = None
    """City walls get a thin dark line along their middle."""


_THIN_BARRIER = BarrierPaint("#444444", 0.4, None)
BARRIER_PAINT: dict[str, BarrierPaint] = {
    # @hedge is @forest: what the map shows is the forest colour.
    "barrier_hedge": BarrierPaint(CARTO_AREAS[_C.FOREST].fill, 5.0, _C.FOREST),
    "barrier_city_wall": BarrierPaint("#919191", 5.0, None, core_colour="#444444"),
    **dict.fromkeys(
        (
            f"barrier_{b}"
            for b in sorted(
                _values("chain embankment ditch fence guard_rail handrail kerb retaining_wall wall")
            )
        ),
        _THIN_BARRIER,
    ),
}
"""carto's ``#barriers`` at z20 (drawn after tunnels, before roads)."""

# --- Tag resolution (carto's SQL, in Python) ---------------------------------------------------------------


_LANDCOVER_KEYS: tuple[tuple[str, frozenset[str]], ...] = (
    ("aeroway", frozenset({"apron", "aerodrome"})),
    (
        "amenity",
        _values(
            "bicycle_parking motorcycle_parking university college school taxi hospital kindergarten "
            "grave_yard prison place_of_worship clinic ferry_terminal marketplace community_centre "
            "social_facility arts_centre parking_space bus_station fire_station police parking"
        ),
    ),
    (
        "landuse",
        _values(
            "quarry vineyard orchard cemetery residential garages meadow grass allotments forest farmyard "
            "farmland greenhouse_horticulture recreation_ground village_green retail industrial railway "
            "commercial brownfield landfill salt_pond construction plant_nursery religious flowerbed"
        ),
    ),
    ("shop", frozenset({"mall"})),
    (
        "leisure",
        _values(
            "swimming_pool playground park recreation_ground garden golf_course miniature_golf sports_centre "
            "stadium pitch ice_rink track dog_park fitness_station water_park"
        ),
    ),
    ("man_made", frozenset({"works", "wastewater_plant", "water_works"})),
    ("wetland", frozenset()),  # natural=wetland, resolved below by its wetland=* subtype
    (
        "natural",
        _values("beach shoal heath mud grassland wood sand scree shingle bare_rock scrub"),
    ),
    ("power", frozenset({"plant", "station", "generator", "sub_station", "substation"})),
    ("tourism", frozenset({"camp_site", "caravan_site", "picnic_site"})),
    ("highway", frozenset({"services", "rest_area"})),
    ("railway", frozenset({"station"})),
)


def landcover_kind(tags: Tags) -> str | None:
    """carto's landcover ``feature``: the first of its keys (in carto's order) whose value it knows."""
    for key, values in _LANDCOVER_KEYS:
        if key == "wetland":
            if tags.get("natural") == "wetland" and "wetland" in tags:
                return f"wetland_{tags['wetland']}"
            continue
        value = tags.get(key)
        if value in values:
            if key == "power" and value in ("station", "sub_station"):
                value = "substation"
            return f"{key}_{value}"
    return None


def bridge_area_kind(tags: Tags) -> str | None:
    """carto's ``#bridge`` selection: ``man_made=bridge`` mapped as an area."""
    return "man_made_bridge" if tags.get("man_made") == "bridge" else None


def water_area_kind(tags: Tags) -> str | None:
    """carto's ``#water-areas`` selection (buildings tagged as water are buildings)."""
    if tags.get("building", "no") != "no":
        return None
    if tags.get("waterway") in ("dock", "riverbank"):
        return f"waterway_{tags['waterway']}"
    if tags.get("landuse") in ("reservoir", "basin"):
        return f"landuse_{tags['landuse']}"
    if tags.get("natural") in ("water", "glacier"):
        return f"natural_{tags['natural']}"
    return None


def building_kind(tags: Tags) -> str | None:
    """``building`` or ``building_major`` (carto's darker fill for stations and places of worship)."""
    if tags.get("building", "no") == "no":
        return None
    major = (
        tags.get("amenity") == "place_of_worship"
        or tags.get("aeroway") == "terminal"
        or tags.get("aerialway") == "station"
        or tags.get("building") == "train_station"
        or tags.get("public_transport") == "station"
    )
    return "building_major" if major else "building"


def highway_area_kind(tags: Tags, *, is_relation: bool) -> str | None:
    """A highway mapped as an area: closed ways need ``area=yes`` (as in osm2pgsql), multipolygons do not."""
    if tags.get("railway") == "platform" or tags.get("highway") == "platform":
        return "highway_platform"
    highway = tags.get("highway")
    if highway is None or not (is_relation or tags.get("area") == "yes"):
        return None
    kind = f"highway_{highway}"
    return kind if kind in HIGHWAY_AREA_PAINT else None


_MINOR_SERVICE = frozenset({"parking_aisle", "drive-through", "driveway"})
_PAVED = _values(
    "paved asphalt cobblestone cobblestone:flattened sett concrete concrete:lanes concrete:plates "
    "paving_stones metal wood unhewn_cobblestone"
)
_UNPAVED = _values(
    "unpaved compacted dirt earth fine_gravel grass grass_paver gravel ground mud pebblestone salt sand "
    "woodchips clay ice snow"
)


def road_kind(tags: Tags) -> str | None:
    """carto's ``feature`` for a highway or railway line (``None`` for what carto does not draw as a road)."""
    if tags.get("area") == "yes":
        return None
    highway = tags.get("highway")
    if highway is not None:
        if highway == "service" and tags.get("service") in _MINOR_SERVICE:
            return "highway_service_minor"
        if highway == "path":
            if tags.get("bicycle") == "designated":
                return "highway_cycleway"
            if tags.get("horse") == "designated":
                return "highway_bridleway"
        if highway in CARTO_ROADS:
            return f"highway_{highway}"
    railway = tags.get("railway")
    if railway == "platform":
        return "highway_platform"
    if railway is not None and f"railway_{railway}" in RAILWAY_PAINT:
        return f"railway_{railway}"
    return None


def waterway_kind(tags: Tags) -> str | None:
    """A waterway line carto draws at z20 (rivers, canals, streams, ditches, drains)."""
    kind = f"waterway_{tags.get('waterway')}"
    return kind if kind in WATERWAY_PAINT else None


def barrier_kind(tags: Tags) -> str | None:
    """A barrier line carto draws; a waterway tagged as a barrier stays a waterway."""
    if tags.get("waterway") in ("river", "canal", "stream", "drain", "ditch"):
        return None
    kind = "barrier_city_wall" if tags.get("historic") == "citywalls" else f"barrier_{tags.get('barrier')}"
    return kind if kind in BARRIER_PAINT else None


def structure(tags: Tags) -> str:
    """``tunnel``, ``bridge`` or ``""``: carto draws tunnels, ordinary roads and bridges as three layers."""
    if tags.get("tunnel") in ("yes", "building_passage", "culvert") or tags.get("covered") == "yes":
        return "tunnel"
    if tags.get("bridge") in (
        "yes",
        "boardwalk",
        "cantilever",
        "covered",
        "low_water_crossing",
        "movable",
        "trestle",
        "viaduct",
    ):
        return "bridge"
    return ""


def surface(tags: Tags) -> str:
    """carto's ``int_surface``: ``paved``, ``unpaved`` or ``""``; it picks the dash pattern of paths."""
    value = tags.get("surface")
    if value in _PAVED:
        return "paved"
    if value in _UNPAVED:
        return "unpaved"
    return ""


_ROAD_Z_ORDER: dict[str, int] = {
    "highway_motorway": 380,
    "highway_trunk": 370,
    "highway_primary": 360,
    "highway_secondary": 350,
    "highway_tertiary": 340,
    "highway_residential": 330,
    "highway_unclassified": 330,
    "highway_road": 330,
    "highway_living_street": 320,
    "highway_pedestrian": 310,
    "highway_raceway": 300,
    "highway_motorway_link": 240,
    "highway_trunk_link": 230,
    "highway_primary_link": 220,
    "highway_secondary_link": 210,
    "highway_tertiary_link": 200,
    "highway_service": 150,
    "highway_service_minor": 150,
    "highway_track": 110,
    "highway_path": 100,
    "highway_footway": 100,
    "highway_bridleway": 100,
    "highway_cycleway": 100,
    "highway_steps": 90,
    "highway_platform": 90,
    "railway_rail": 440,
    "railway_tram": 410,
}


def road_z_order(kind: str) -> int:
    """carto's (osm2pgsql lua) z_order: what is drawn above what among roads of one layer."""
    return _ROAD_Z_ORDER.get(kind, 420 if kind.startswith("railway_") else 0)


def layer(tags: Tags) -> int:
    """OSM ``layer=*`` as carto reads it: an integer, 0 when absent or unreadable."""
    try:
        return max(-10, min(10, int(tags.get("layer", "0"))))
    except ValueError:
        return 0
