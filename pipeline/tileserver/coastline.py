"""The sea of an extract, from its ``natural=coastline`` ways, as osmcoastline makes it for the planet.

carto draws the sea from a separate download (``water_polygons``, made by osmcoastline); offline, the same
polygons are made here from the extract itself, clipped to its bbox. OSM's convention is that land lies on
the left of a coastline way and water on its right. Pieces that a clipped extract cut off are carried on to
the bbox edge, every line is noded with the bbox's outline, and each face of the resulting planar map is
sea when more of its coastline runs along it with water on the face's side than with land
(docs/pipeline.md, the store section). No coastline: no sea.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely

Bbox = tuple[float, float, float, float]
Coordinates = Sequence[tuple[float, float]]

_HEADING_SPAN = 0.02
"""A loose end's heading is taken over this share of the bbox's diagonal (or the whole piece if shorter)."""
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


def _nearest_exit(point: np.ndarray, bbox: Bbox) -> tuple[float, float]:
    """The point of the bbox edge nearest to ``point`` (inside the bbox)."""
    minx, miny, maxx, maxy = bbox
    x, y = float(point[0]), float(point[1])
    gaps = (x - minx, maxx - x, y - miny, maxy - y)
    return ((minx, y), (maxx, y), (x, miny), (x, maxy))[int(np.argmin(gaps))]


def _ray_exit(point: np.ndarray, heading: np.ndarray, bbox: Bbox) -> tuple[float, float] | None:
    """Where the ray from ``point`` along ``heading`` meets the bbox edge (None for a zero heading)."""
    minx, miny, maxx, maxy = bbox
    x, y = float(point[0]), float(point[1])
    dx, dy = float(heading[0]), float(heading[1])
    exits = []
    if dx:
        t = ((maxx if dx > 0 else minx) - x) / dx
        exits.append((t, (maxx if dx > 0 else minx, min(max(y + t * dy, miny), maxy))))
    if dy:
        t = ((maxy if dy > 0 else miny) - y) / dy
        exits.append((t, (min(max(x + t * dx, minx), maxx), maxy if dy > 0 else miny)))
    return min(exits)[1] if exits else None


def _heading(piece: shapely.LineString, at_end: bool, span: float) -> np.ndarray:
    """The direction in which ``piece`` runs out through its end (or, backwards, through its start),
    taken over its last ``span`` of length, so that one short jog does not decide it."""
    length = float(piece.length)
    back = min(span, length)
    inner, outer = (length - back, length) if at_end else (back, 0.0)
    return np.subtract(piece.interpolate(outer).coords[0], piece.interpolate(inner).coords[0])


def _on_edge(point: np.ndarray, bbox: Bbox) -> bool:
    minx, miny, maxx, maxy = bbox
    return bool(min(point[0] - minx, maxx - point[0], point[1] - miny, maxy - point[1]) <= 0)


def _closures(pieces: Sequence[shapely.LineString], bbox: Bbox) -> list[shapely.LineString]:
    """Lines that carry the loose ends of open pieces to the bbox edge.

    A clipped extract drops the node beyond its edge, so a piece that leaves the extract stops short of it:
    the end is carried on in the direction the piece was heading, or to the nearest point of the edge where
    that line would cross the coastline. Points on the edge take its coordinate exactly, so that noding meets
    the outline there.
    """
    minx, miny, maxx, maxy = bbox
    span = _HEADING_SPAN * float(np.hypot(maxx - minx, maxy - miny))
    coast = shapely.union_all(list(pieces))
    closures = []
    for piece in pieces:
        if piece.is_closed:
            continue
        coords = shapely.get_coordinates(piece)
        for at_end, point in ((False, coords[0]), (True, coords[-1])):
            if _on_edge(point, bbox):
                continue
            exit_point = _ray_exit(point, _heading(piece, at_end, span), bbox)
            line = None if exit_point is None else shapely.LineString([point, exit_point])
            if line is None or shapely.crosses(line, coast):
                line = shapely.LineString([point, _nearest_exit(point, bbox)])
            closures.append(line)
    return closures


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
