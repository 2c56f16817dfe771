"""``python -m pipeline.tileserver.carto up --osm FILE [--port 8080] | down | status``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pipeline.base import environment
from pipeline.base.errors import PipelineError
from pipeline.tileserver.carto.stack import down, load_state, up


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.tileserver.carto", description=__doc__)
    parser.add_argument("--state-dir", type=Path, default=environment.carto_dir())
    commands = parser.add_subparsers(dest="command", required=True)
    start = commands.add_parser("up", help="install, import and serve (idempotent)")
    start.add_argument("--osm", type=Path, required=True)
    start.add_argument("--port", type=int, default=8080)
    commands.add_parser("down", help="stop the processes that `up` started")
    commands.add_parser("status", help="print the running stack's URL")
    args = parser.parse_args()
    try:
        if args.command == "up":
            up(args.osm, args.port, args.state_dir)
        elif args.command == "down":
            down(args.state_dir)
        else:
            state = load_state(args.state_dir)
            print(state.url_template if state else "not running")
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


sys.exit(main())
