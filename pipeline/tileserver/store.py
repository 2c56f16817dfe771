"""The indexed feature store: an OSM extract read once into a SQLite file that Mapnik renders from.

The role osm2pgsql + PostGIS play for the real carto stack: every polygon and line carto draws, resolved to
its carto ``kind`` (:mod:`.features`), in EPSG:3857 and carto's drawing order, one R-tree-indexed table per
carto layer, with the sea made from the coastline (:mod:`.coastline`) as osmcoastline makes carto's
(docs/pipeline.md). Cached under ``HMP_CACHE_DIR`` by the extract's sha256 and the format version.
"""

from __future__ import annotations

import json
import math
import sqlite3
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import osmium
import shapely

from pipeline.base import environment
from pipeline.base.atomic import atomic_path, file_sha256
from pipeline.base.errors import TileServerError
from pipeline.tiles.tilemath import EARTH_RADIUS_M
from pipeline.tileserver import coastline, features

STORE_FORMAT_VERSION = 6
"""Bump when the tables, the tag resolution or the geometry handling change: old caches are then rebuilt.
5: the sea (``water_polygons``), built from the extract's coastline. 6: ``man_made=bridge`` areas
(``bridge_areas``), which carto draws over water."""

AREA_TABLES = ("water_polygons", "landcover", "water_areas", "bridge_areas", "buildings", "highway_areas")
LINE_TABLES = ("water_lines", "barriers", "tunnels", "roads", "bridges")
LAYER_TABLES = AREA_TABLES + LINE_TABLES
"""One table per carto layer; lines also carry ``surface`` (paths are dashed by it) and ``structure``.
``water_polygons`` holds the sea, as the table of that name that osmcoastline's download fills for carto."""

_MAX_LAT = 85.0511287798
_POLYGONAL = ("Polygon", "MultiPolygon")


@dataclass(frozen=True)
class FeatureStore:
    """A built store: the SQLite file Mapnik reads, and what it was built from."""

    path: Path
    extract_sha256: str
    bounds_wgs84: tuple[float, float, float, float]
    """``(west, south, east, north)`` of the extract (its header box, or its data extent)."""
    feature_counts: Mapping[str, int] = field(default_factory=dict)

    @property
    def extent_3857(self) -> tuple[float, float, float, float]:
        """The extract's bounds in EPSG:3857 metres."""
        west, south, east, north = self.bounds_wgs84
        (minx, maxx), (miny, maxy) = _mercator(np.array([west, east]), np.array([south, north]))
        return float(minx), float(miny), float(maxx), float(maxy)


def default_cache_dir() -> Path:
    """Where stores and rendered tiles go unless a caller says: ``<HMP_CACHE_DIR>/tileserver``."""
    return environment.cache_dir() / "tileserver"


def extract_bounds(osm_path: str | Path) -> tuple[float, float, float, float]:
    """``(west, south, east, north)`` in WGS84 of an extract: its header box, else the extent of its nodes."""
    path = _checked_extract(osm_path)
    try:
        box = osmium.io.Reader(str(path), osmium.osm.NOTHING).header().box()
        if box.valid():
            return box.bottom_left.lon, box.bottom_left.lat, box.top_right.lon, box.top_right.lat
        lons: list[float] = []
        lats: list[float] = []
        for node in osmium.FileProcessor(str(path), osmium.osm.NODE):
            assert isinstance(node, osmium.osm.Node)  # what the NODE filter lets through
            lons.append(node.location.lon)
            lats.append(node.location.lat)
    except RuntimeError as exc:
        raise TileServerError(f"{path}: not a readable OSM extract ({exc})") from exc
    if not lons:
        raise TileServerError(f"{path}: the extract has no header bounds and no nodes")
    return min(lons), min(lats), max(lons), max(lats)


def extract_sha256(osm_path: str | Path) -> str:
    """sha256 of the extract's bytes: the cache key of everything derived from it."""
    return file_sha256(_checked_extract(osm_path))


def build_store(osm_path: str | Path, cache_dir: str | Path | None = None) -> FeatureStore:
    """The store of ``osm_path``: reused from ``cache_dir`` when already built, else built once and cached."""
    path = _checked_extract(osm_path)
    sha = extract_sha256(path)
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    db_path = cache / f"store-v{STORE_FORMAT_VERSION}-{sha}.sqlite"
    if db_path.exists():
        try:
            return open_store(db_path)
        except TileServerError:
            pass  # a foreign or damaged file under our name: rebuild it
    bounds = extract_bounds(path)
    started = time.perf_counter()
    rows, coastlines = _read_extract(path)
    rows.extend(_sea_rows(coastlines, bounds))
    with atomic_path(db_path) as tmp:
        counts = _write_database(tmp, rows)
        _write_meta(
            tmp,
            {
                "format_version": STORE_FORMAT_VERSION,
                "extract_sha256": sha,
                "extract_name": path.name,
                "bounds_wgs84": list(bounds),
                "feature_counts": counts,
                "build_seconds": round(time.perf_counter() - started, 3),
            },
        )
    return open_store(db_path)


def open_store(db_path: str | Path) -> FeatureStore:
    """Open a built store file (checks its format version)."""
    path = Path(db_path)
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as db:
            meta = {k: json.loads(v) for k, v in db.execute("SELECT key, value FROM meta")}
    except sqlite3.DatabaseError as exc:
        raise TileServerError(f"{path}: not a feature store ({exc})") from exc
    if meta.get("format_version") != STORE_FORMAT_VERSION:
        raise TileServerError(
            f"{path}: store format {meta.get('format_version')!r}, expected {STORE_FORMAT_VERSION}"
        )
    return FeatureStore(
        path=path,
        extract_sha256=meta["extract_sha256"],
        bounds_wgs84=tuple(meta["bounds_wgs84"]),
        feature_counts=meta["feature_counts"],
    )


def sea_polygons(store: FeatureStore) -> list[bytes]:
    """The store's sea as EPSG:3857 WKB polygons: what the carto stack loads into its ocean tables."""
    with sqlite3.connect(f"file:{store.path}?mode=ro", uri=True) as db:
        return [bytes(g) for (g,) in db.execute("SELECT geom FROM water_polygons ORDER BY id")]


# --- reading the extract ------------------------------------------------------------------------------------


@dataclass
class _Row:
    """One feature before projection: WGS84 WKB (or coordinates), its table's columns and sort key."""

    table: str
    kind: str
    geometry: str | list[tuple[float, float]]
    polygon: bool
    sort_key: tuple[float, ...]
    surface: str = ""
    structure: str = ""


def _checked_extract(osm_path: str | Path) -> Path:
    path = Path(osm_path)
    if not path.is_file():
        raise TileServerError(f"{path}: OSM extract not found (expected an .osm.pbf file)")
    return path


def _area_rows(tags: features.Tags, osm_id: int, geometry: str | list, *, is_relation: bool) -> list[_Row]:
    """The area tables a polygon belongs to (a school building is a school area *and* a building)."""
    rows = []
    lay = features.layer(tags)
    for table, kind in (
        ("landcover", features.landcover_kind(tags)),
        ("water_areas", features.water_area_kind(tags)),
        ("bridge_areas", features.bridge_area_kind(tags)),
        ("buildings", features.building_kind(tags)),
        ("highway_areas", features.highway_area_kind(tags, is_relation=is_relation)),
    ):
        if kind is not None:
            # The negative area is filled in after projection: carto orders by layer, then way_area DESC.
            rows.append(_Row(table, kind, geometry, True, (lay, 0.0, osm_id)))
    return rows


def _line_rows(tags: features.Tags, osm_id: int, geometry: str | list) -> list[_Row]:
    """The line tables a way belongs to (a kerb can be a footway and a barrier)."""
    rows = []
    lay, structure, surface = features.layer(tags), features.structure(tags), features.surface(tags)
    road = features.road_kind(tags)
    if road is not None:
        table = {"tunnel": "tunnels", "bridge": "bridges", "": "roads"}[structure]
        key = (lay, features.road_z_order(road), road.startswith("railway_"), osm_id)
        rows.append(_Row(table, road, geometry, False, key, surface, structure))
    for table, kind in (
        ("water_lines", features.waterway_kind(tags)),
        ("barriers", features.barrier_kind(tags)),
    ):
        if kind is not None:
            rows.append(_Row(table, kind, geometry, False, (lay, osm_id), surface, structure))
    return rows


def _way_coordinates(way: osmium.osm.Way) -> list[tuple[float, float]]:
    """The way's nodes that lie in the extract (clipped extracts miss some; osm2pgsql drops them too)."""
    return [(n.location.lon, n.location.lat) for n in way.nodes if n.location.valid()]


def _valid_runs(way: osmium.osm.Way) -> list[list[tuple[float, float]]]:
    """The runs of consecutive nodes that lie in the extract: a clipped way falls apart where it left it."""
    runs: list[list[tuple[float, float]]] = [[]]
    for node in way.nodes:
        if node.location.valid():
            runs[-1].append((node.location.lon, node.location.lat))
        elif runs[-1]:
            runs.append([])
    return [run for run in runs if len(run) >= 2]


def _sea_rows(coastlines: list[list[tuple[float, float]]], bounds: tuple[float, ...]) -> list[_Row]:
    """The sea inside the extract's bounds, one row per polygon (none without a coastline)."""
    west, south, east, north = bounds
    sea = coastline.sea_polygon(coastlines, (west, south, east, north))
    return [
        _Row("water_polygons", "ocean", shapely.to_wkb(part, hex=True), True, (0, 0.0, i))
        for i, part in enumerate(shapely.get_parts(sea))
    ]


def _read_extract(path: Path) -> tuple[list[_Row], list[list[tuple[float, float]]]]:
    """Every feature carto draws, in file order (relations come as osmium-assembled multipolygons), and
    the coastline ways as runs of WGS84 coordinates in their OSM direction."""
    wkb = osmium.geom.WKBFactory()
    rows: list[_Row] = []
    coastlines: list[list[tuple[float, float]]] = []
    processor = (
        osmium.FileProcessor(str(path))
        .with_areas()
        .with_filter(osmium.filter.EntityFilter(osmium.osm.WAY | osmium.osm.AREA))
        .with_filter(osmium.filter.EmptyTagFilter())
    )
    try:
        for obj in processor:
            tags = {t.k: t.v for t in obj.tags}
            if isinstance(obj, osmium.osm.Area):
                if obj.from_way():
                    continue  # closed ways are handled below, also when clipped
                try:
                    geometry = wkb.create_multipolygon(obj)
                except RuntimeError:
                    continue  # a multipolygon whose members the extract cut off
                rows.extend(_area_rows(tags, obj.id, geometry, is_relation=True))
                continue
            assert isinstance(obj, osmium.osm.Way)  # the entity filter lets ways and areas through
            if tags.get("natural") == "coastline":
                coastlines.extend(_valid_runs(obj))
            closed = len(obj.nodes) >= 4 and obj.nodes[0].ref == obj.nodes[-1].ref
            line: str | list[tuple[float, float]]
            try:
                line = wkb.create_linestring(obj)
            except (RuntimeError, osmium.InvalidLocationError):
                line = _way_coordinates(obj)
                if len(line) < 2:
                    continue
            areas = _area_rows(tags, 2 * obj.id, line, is_relation=False) if closed else []
            if tags.get("area") == "no":
                areas = []
            rows.extend(areas)
            if not any(r.table == "highway_areas" for r in areas):
                rows.extend(_line_rows(tags, 2 * obj.id, line))
    except RuntimeError as exc:
        raise TileServerError(f"{path}: not a readable OSM extract ({exc})") from exc
    return rows, coastlines


# --- projecting and writing ---------------------------------------------------------------------------------


def _mercator(lon: np.ndarray, lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Spherical Web Mercator (EPSG:3857), vectorised."""
    lat = np.clip(lat, -_MAX_LAT, _MAX_LAT)
    x = np.radians(lon) * EARTH_RADIUS_M
    y = np.log(np.tan(math.pi / 4 + np.radians(lat) / 2)) * EARTH_RADIUS_M
    return x, y


def _project(coords: np.ndarray) -> np.ndarray:
    x, y = _mercator(coords[:, 0], coords[:, 1])
    return np.column_stack([x, y])


def _to_geometries(rows: list[_Row]) -> np.ndarray:
    """Shapely geometries in EPSG:3857; closed ways become polygons, and invalid polygons are dropped.

    Dropping, not repairing, is what osm2pgsql does, so a way cut by the extract's edge that no longer
    closes cleanly is missing here as in the carto stack, instead of a wrong shape spanning the gap.
    """
    geoms = np.empty(len(rows), dtype=object)
    for i, row in enumerate(rows):
        if isinstance(row.geometry, str):
            geoms[i] = shapely.from_wkb(row.geometry)
        else:
            geoms[i] = shapely.LineString(row.geometry)
    geoms = shapely.transform(geoms, _project)
    for i, row in enumerate(rows):
        if row.polygon and geoms[i].geom_type == "LineString":
            ring = shapely.get_coordinates(geoms[i])
            # A clipped way whose first node is missing no longer closes: osm2pgsql makes no polygon of it.
            closes = len(ring) >= 4 and bool((ring[0] == ring[-1]).all())
            geoms[i] = shapely.Polygon(ring) if closes else None
    polygonal = np.array([g is not None and g.geom_type in _POLYGONAL for g in geoms])
    invalid = polygonal & ~shapely.is_valid(np.where(polygonal, geoms, None))
    geoms[invalid] = None
    return geoms


def _write_database(db_path: Path, rows: list[_Row]) -> dict[str, int]:
    geoms = _to_geometries(rows)
    keep = [i for i, g in enumerate(geoms) if g is not None and not g.is_empty]
    areas = dict(zip(keep, shapely.area(geoms[keep]).tolist(), strict=True))
    by_table: dict[str, list[int]] = {t: [] for t in LAYER_TABLES}
    for i in keep:
        by_table[rows[i].table].append(i)

    def order(i: int) -> tuple[float, ...]:
        key = rows[i].sort_key
        # Area tables: (layer, -area, id), i.e. big areas first, as carto's ORDER BY way_area DESC.
        return (key[0], -areas[i], key[2]) if rows[i].polygon else key

    counts: dict[str, int] = {}
    db = sqlite3.connect(db_path)
    try:
        db.execute("PRAGMA journal_mode=OFF")
        db.execute("PRAGMA synchronous=OFF")
        for table, members in by_table.items():
            members.sort(key=order)
            _create_table(db, table)
            _insert(db, table, ((rows[i], geoms[i]) for i in members))
            counts[table] = len(members)
        db.commit()
    finally:
        db.close()
    return counts


def _create_table(db: sqlite3.Connection, table: str) -> None:
    extra = ", surface TEXT NOT NULL, structure TEXT NOT NULL" if table in LINE_TABLES else ""
    db.execute(
        f"CREATE TABLE {table} (id INTEGER PRIMARY KEY, geom BLOB NOT NULL, kind TEXT NOT NULL{extra})"
    )
    db.execute(f'CREATE VIRTUAL TABLE "idx_{table}_geom" USING rtree(pkid, xmin, xmax, ymin, ymax)')


def _insert(db: sqlite3.Connection, table: str, members: Iterable[tuple[_Row, shapely.Geometry]]) -> None:
    """Rows get ids 1, 2, ... in drawing order; Mapnik reads them back in id order."""
    lines = table in LINE_TABLES
    sql = f"INSERT INTO {table} VALUES (?, ?, ?{', ?, ?' if lines else ''})"
    for pkid, (row, geom) in enumerate(members, start=1):
        values: tuple = (pkid, shapely.to_wkb(geom), row.kind) + (
            (row.surface, row.structure) if lines else ()
        )
        db.execute(sql, values)
        minx, miny, maxx, maxy = geom.bounds
        db.execute(f'INSERT INTO "idx_{table}_geom" VALUES (?, ?, ?, ?, ?)', (pkid, minx, maxx, miny, maxy))


def _write_meta(db_path: Path, meta: Mapping[str, object]) -> None:
    with sqlite3.connect(db_path) as db:
        db.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
        db.executemany("INSERT INTO meta VALUES (?, ?)", [(k, json.dumps(v)) for k, v in meta.items()])
    db.close()
