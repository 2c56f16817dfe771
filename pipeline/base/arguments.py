"""Command lines of both packages, as a user expects them of argparse and does not get by default:

- a mistyped option is refused by the subcommand it was given to, with that subcommand's usage and the
  option it most likely meant (argparse's own answer comes from the top-level parser, whose usage names only
  the subcommands);
- every subcommand's ``--help`` opens with what it does (its one-line help, where it has no description of
  its own), and every option shows its default, where it has one and its help does not already say it;
- output piped into a reader that stops early (``| head``) ends the command quietly, as it ends ``ls``.
"""

from __future__ import annotations

import argparse
import difflib
import os
import sys
from collections.abc import Callable, Sequence
from typing import NoReturn

SIGPIPE_STATUS = 141
"""The exit status of a command whose reader went away: 128 + SIGPIPE, as the shell's own tools give."""


class DefaultsShown(argparse.RawDescriptionHelpFormatter):
    """Descriptions as written, and ``(default: X)`` after an option's help where X says something."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if not action.option_strings or default in (None, False, [], argparse.SUPPRESS) or "default" in text:
            return text
        shown = ",".join(map(str, default)) if isinstance(default, list | tuple) else default
        return f"{text} (default: {shown})" if text else f"default: {shown}"


def parse(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    """``parser.parse_args(argv)``, with every subcommand described, and unknown arguments refused by the
    innermost subcommand chosen."""
    described(parser)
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


def described(parser: argparse.ArgumentParser) -> None:
    """Give ``parser`` and its subcommands, all the way down, the :class:`DefaultsShown` help, and each
    subcommand without a description its one-line help."""
    if parser.formatter_class is argparse.HelpFormatter:
        parser.formatter_class = DefaultsShown
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {choice.dest: choice.help or "" for choice in action._choices_actions}
            for name, sub in action.choices.items():
                said = helps.get(name, "")
                if sub.description is None and said:
                    sub.description = said[:1].upper() + said[1:] + "."
                sub.formatter_class = DefaultsShown
                described(sub)


def exit_with(main: Callable[[], int]) -> NoReturn:
    """Exit with ``main()``'s status; a closed stdout (the reader of a pipe stopped) exits with
    :data:`SIGPIPE_STATUS` and no traceback. stdout is pointed at /dev/null first, so that the interpreter's
    last flush of what is still buffered does not fail again."""
    try:
        code = main()
        sys.stdout.flush()
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(SIGPIPE_STATUS)
    sys.exit(code)
