"""``python -m pipeline.tileserver``: serve an extract's tiles, or write the ground truth of a box.

    python -m pipeline.tileserver --osm city.osm.pbf [--host 127.0.0.1] [--port 8080] [--max-zoom 20]
    python -m pipeline.tileserver truth --osm city.osm.pbf --bbox-3857 MINX MINY MAXX MAXY \\
        --size W H --out classes.png

Serving prints the URL template once the port is bound and runs until SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

from pipeline.errors import TileServerError
from pipeline.tileserver.server import DEFAULT_MAX_ZOOM, HIGHEST_MAX_ZOOM, EmbeddedTileServer
from pipeline.tileserver.store import default_cache_dir
from pipeline.tileserver.truth import truth_raster, write_truth_png


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--osm", type=Path, required=True, help="the OSM extract (.osm.pbf)")
    cache_dir = default_cache_dir()
    parser.add_argument(
        "--cache-dir", type=Path, default=cache_dir, help=f"store and tile cache (default {cache_dir})"
    )


def _serve_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m pipeline.tileserver",
        description="Serve carto-coloured, label-free XYZ tiles of an OSM extract (see also 'truth').",
    )
    _common(parser)
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=0, help="port to bind (default: any free port)")
    parser.add_argument(
        "--max-zoom",
        type=int,
        default=DEFAULT_MAX_ZOOM,
        choices=range(HIGHEST_MAX_ZOOM + 1),
        metavar=f"0..{HIGHEST_MAX_ZOOM}",
        help=f"highest zoom served; above it tiles are 404 (default {DEFAULT_MAX_ZOOM})",
    )
    parser.add_argument("--metatile", type=int, default=8, help="tiles per metatile side (default 8)")
    parser.add_argument("--verbose", action="store_true", help="log every request to stderr")
    return parser


def _truth_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m pipeline.tileserver truth",
        description="Write the class-id raster (uint8 PNG, 255 = no class) the server draws for a box.",
    )
    _common(parser)
    parser.add_argument(
        "--bbox-3857", type=float, nargs=4, required=True, metavar=("MINX", "MINY", "MAXX", "MAXY")
    )
    parser.add_argument(
        "--size", type=int, nargs=2, required=True, metavar=("W", "H"), help="raster size in px"
    )
    parser.add_argument("--out", type=Path, required=True, help="output PNG")
    return parser


def _serve(args: argparse.Namespace) -> int:
    def stop(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    server = EmbeddedTileServer(
        args.osm, args.cache_dir, args.host, args.port, args.max_zoom, args.metatile, args.verbose
    )
    with server:
        print(server.url_template, flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            threading.Event().wait()
    return 0


def _truth(args: argparse.Namespace) -> int:
    raster = truth_raster(args.osm, tuple(args.bbox_3857), tuple(args.size), args.cache_dir)
    write_truth_png(args.out, raster)
    print(args.out)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; ``truth`` as the first argument selects the ground-truth command."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv[:1] == ["truth"]:
            return _truth(_truth_parser().parse_args(argv[1:]))
        if argv[:1] == ["serve"]:
            argv = argv[1:]
        return _serve(_serve_parser().parse_args(argv))
    except TileServerError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
