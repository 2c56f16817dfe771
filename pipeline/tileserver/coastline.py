"""The sea of an extract, from its ``natural=coastline`` ways, as osmcoastline makes it for the planet.

carto draws the sea from a separate download (``water_polygons``, made by osmcoastline); offline, the same
polygons are made here from the extract itself, clipped to its bbox. OSM's convention is that land lies on
the left of a coastline way and water on its right. Pieces that a clipped extract cut off are extended to
the nearest point of the bbox edge, every line is noded with the bbox's outline, and each face of the
resulting planar map is sea when more of its coastline runs along it with water on the face's side than
with land (docs/pipeline.md, the store section). No coastline: no sea.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely

Bbox = tuple[float, float, float, float]
Coordinates = Sequence[tuple[float, float]]

_SIDE_OFFSET = 1e-4
"""How far beside a segment's midpoint, as a fraction of its length, its two sides are probed."""


def coastline_pieces(lines: Sequence[Coordinates], bbox: Bbox) -> list[shapely.LineString]:
    """The coastline inside ``bbox``, joined end to end where ways meet, in the ways' own direction."""
    segments = [shapely.LineString(c) for c in lines if len(c) >= 2]
    if not segments:
        return []
    merged = shapely.line_merge(shapely.MultiLineString(segments), directed=True)
    # clip_by_rect walks each line, so the pieces keep their direction (an overlay need not).
    clipped = shapely.clip_by_rect(merged, *bbox)
    parts = shapely.get_parts(shapely.line_merge(clipped, directed=True))
    return [p for p in parts if p.geom_type == "LineString" and p.length > 0]


def _to_edge(point: np.ndarray, bbox: Bbox) -> shapely.LineString | None:
    """The short line from a loose end to the nearest point of the bbox edge (None if it is on the edge).

    The point on the edge takes the edge's coordinate exactly, so that noding meets the outline there.
    """
    minx, miny, maxx, maxy = bbox
    x, y = float(point[0]), float(point[1])
    gaps = (x - minx, maxx - x, y - miny, maxy - y)
    side = int(np.argmin(gaps))
    if gaps[side] <= 0:
        return None
    nearest = ((minx, y), (maxx, y), (x, miny), (x, maxy))[side]
    return shapely.LineString([(x, y), nearest])


def _closures(pieces: Sequence[shapely.LineString], bbox: Bbox) -> list[shapely.LineString]:
    """Lines that carry the loose ends of open pieces to the bbox edge (a clipped extract drops the node
    beyond its edge, so a piece that leaves the extract stops short of it)."""
    ends: list[shapely.LineString | None] = []
    for piece in pieces:
        if piece.is_closed:
            continue
        coords = shapely.get_coordinates(piece)
        ends.extend((_to_edge(coords[0], bbox), _to_edge(coords[-1], bbox)))
    return [e for e in ends if e is not None]


def _side_points(pieces: Sequence[shapely.LineString]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points just right (water) and just left (land) of every segment's midpoint, and the segment lengths."""
    rights, lefts, lengths = [], [], []
    for piece in pieces:
        coords = shapely.get_coordinates(piece)
        start, end = coords[:-1], coords[1:]
        delta = end - start
        length = np.hypot(delta[:, 0], delta[:, 1])
        keep = length > 0
        mid = (start + end)[keep] / 2
        # (dy, -dx) points to the right of the direction of travel.
        normal = np.column_stack([delta[keep, 1], -delta[keep, 0]]) * _SIDE_OFFSET
        rights.append(mid + normal)
        lefts.append(mid - normal)
        lengths.append(length[keep])
    return np.concatenate(rights), np.concatenate(lefts), np.concatenate(lengths)


def _face_weights(faces: np.ndarray, points: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The summed weight of the points that fall in each face."""
    tree = shapely.STRtree(faces)
    point_index, face_index = tree.query(shapely.points(points), predicate="within")
    return np.bincount(face_index, weights=weights[point_index], minlength=len(faces))


def sea_polygon(lines: Sequence[Coordinates], bbox: Bbox) -> shapely.Geometry:
    """The sea inside ``bbox`` (polygonal, possibly empty) bounded by the coastline ``lines``.

    ``lines`` are coastline ways as coordinate lists in their OSM direction (land on the left), in any
    planar coordinates that ``bbox = (minx, miny, maxx, maxy)`` shares; ways may be split where the extract
    lost nodes. A closed ring drawn counter-clockwise is an island; clockwise, a lake of sea in the land.
    """
    pieces = coastline_pieces(lines, bbox)
    if not pieces:
        return shapely.Polygon()
    outline = shapely.box(*bbox).exterior
    noded = shapely.union_all([outline, *pieces, *_closures(pieces, bbox)])
    faces = shapely.get_parts(shapely.polygonize(shapely.get_parts(noded)))
    if len(faces) == 0:
        return shapely.Polygon()
    rights, lefts, lengths = _side_points(pieces)
    water = _face_weights(faces, rights, lengths)
    land = _face_weights(faces, lefts, lengths)
    sea = faces[water > land]
    return shapely.union_all(sea) if len(sea) else shapely.Polygon()
