"""``python -m pipeline.tileserver``: serve an extract's tiles, or write the ground truth of a box.

    python -m pipeline.tileserver --osm city.osm.pbf [--host 127.0.0.1] [--port 8080] [--max-zoom 20]
    python -m pipeline.tileserver truth --osm city.osm.pbf --bbox-3857 MINX MINY MAXX MAXY \\
        --size W H --out classes.png [--max-memory-gib 4]

Serving prints the URL template once the port is bound and runs until SIGINT or SIGTERM. ``truth`` checks
its box and size (and the memory the size takes) before it builds or renders anything.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

from pipeline.base.errors import TileServerError
from pipeline.tileserver.server import (
    DEFAULT_MAX_CACHE_GIB,
    DEFAULT_MAX_CONNECTIONS,
    DEFAULT_MAX_ZOOM,
    DEFAULT_TIMEOUT_S,
    HIGHEST_MAX_ZOOM,
    EmbeddedTileServer,
)
from pipeline.tileserver.store import default_cache_dir
from pipeline.tileserver.truth import TRUTH_BYTES_PER_PX, truth_bytes, truth_raster, write_truth_png

DEFAULT_TRUTH_MEMORY_GIB = 4.0
"""What ``truth`` may take unless told more: about an 8000 x 8000 px raster."""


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
    parser.add_argument(
        "--timeout-s",
        type=float,
        default=DEFAULT_TIMEOUT_S,
        help=f"seconds a client has to send a request, or to take a reply (default {DEFAULT_TIMEOUT_S:g})",
    )
    parser.add_argument(
        "--max-connections",
        type=int,
        default=DEFAULT_MAX_CONNECTIONS,
        help=f"connections served at once; a newcomer takes the slot of the longest idle one, else gets 503 "
        f"(default {DEFAULT_MAX_CONNECTIONS})",
    )
    parser.add_argument(
        "--max-cache-gib",
        type=float,
        default=DEFAULT_MAX_CACHE_GIB,
        help=f"the rendered tiles' disk cache stops growing here; past it tiles are drawn for each request "
        f"(default {DEFAULT_MAX_CACHE_GIB:g})",
    )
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
    parser.add_argument(
        "--max-memory-gib",
        type=float,
        default=DEFAULT_TRUTH_MEMORY_GIB,
        help=f"refuse a --size that needs more memory (default {DEFAULT_TRUTH_MEMORY_GIB:g}; "
        f"{TRUTH_BYTES_PER_PX} bytes per pixel)",
    )
    return parser


def _serve(args: argparse.Namespace) -> int:
    def stop(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    server = EmbeddedTileServer(
        args.osm,
        args.cache_dir,
        args.host,
        args.port,
        args.max_zoom,
        args.metatile,
        args.verbose,
        args.timeout_s,
        args.max_connections,
        args.max_cache_gib,
    )
    with server:
        print(server.url_template, flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            threading.Event().wait()
    return 0


def _check_truth_request(args: argparse.Namespace) -> None:
    """Refuse a box or size that cannot be drawn, before the store is built or memory taken."""
    minx, miny, maxx, maxy = args.bbox_3857
    if not all(math.isfinite(v) for v in args.bbox_3857) or not (minx < maxx and miny < maxy):
        box = " ".join(f"{v:g}" for v in args.bbox_3857)
        raise TileServerError(
            f"--bbox-3857 {box}: must be a non-empty box, finite numbers with MINX < MAXX and MINY < MAXY"
        )
    width, height = args.size
    if width < 1 or height < 1:
        raise TileServerError(f"--size {width} {height}: width and height must be at least 1 px")
    limit_gib = args.max_memory_gib
    if not limit_gib > 0:
        raise TileServerError(f"--max-memory-gib {limit_gib:g}: must be a positive number of GiB")
    need_gib = truth_bytes((width, height)) / 2**30
    if need_gib > limit_gib:
        raise TileServerError(
            f"--size {width} {height} needs {need_gib:,.1f} GiB of memory ({width * height:,} px × "
            f"{TRUTH_BYTES_PER_PX} bytes), above the limit of {limit_gib:g} GiB: draw a smaller size, or "
            f"pass --max-memory-gib {math.ceil(need_gib)} if this machine has it"
        )


def _truth(args: argparse.Namespace) -> int:
    _check_truth_request(args)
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
