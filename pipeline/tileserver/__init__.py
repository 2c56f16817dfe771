"""The embedded tile server: an OSM extract -> indexed store -> carto-coloured Mapnik style -> HTTP.

It stands in for the real openstreetmap-carto stack (PostGIS, osm2pgsql, renderd, mod_tile) when a city is
small enough to render on the fly, and the pipeline talks to it over HTTP exactly as to any XYZ server. It
also draws the exact class raster of what it serves (:func:`truth_raster`), to measure the classifier.
"""

from pipeline.tileserver.mapnik_style import Paint, style_xml
from pipeline.tileserver.render import TileRenderer, line_scale_factor, render_image
from pipeline.tileserver.server import EmbeddedTileServer
from pipeline.tileserver.store import FeatureStore, build_store, extract_bounds, open_store
from pipeline.tileserver.truth import decode_truth, truth_raster, write_truth_png

__all__ = [
    "EmbeddedTileServer",
    "FeatureStore",
    "Paint",
    "TileRenderer",
    "build_store",
    "decode_truth",
    "extract_bounds",
    "line_scale_factor",
    "open_store",
    "render_image",
    "style_xml",
    "truth_raster",
    "write_truth_png",
]
