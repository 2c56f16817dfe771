"""Command lines of both packages: a mistyped option is refused by the subcommand it was given to, with
that subcommand's usage and the option it most likely meant. argparse's own answer comes from the top-level
parser, whose usage names only the subcommands."""

from __future__ import annotations

import argparse
import difflib
from collections.abc import Sequence


def parse(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    """``parser.parse_args(argv)``, with unknown arguments refused by the innermost subcommand chosen."""
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        chosen = innermost(parser, args)
        options = [o for action in chosen._actions for o in action.option_strings]
        flags = [u.split("=")[0] for u in unknown if u.startswith("-")]
        near = difflib.get_close_matches(flags[0], options, n=1, cutoff=0.75) if flags else []
        hint = f" (did you mean {near[0]}?)" if near else ""
        chosen.error(f"unrecognized arguments: {' '.join(unknown)}{hint}")
    return args


def innermost(parser: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.ArgumentParser:
    """The subcommand's parser ``args`` went through, subcommands within subcommands followed down."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            name = getattr(args, action.dest, None)
            if name in action.choices:
                return innermost(action.choices[name], args)
    return parser
