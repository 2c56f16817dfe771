"""A mistyped option is refused by the subcommand it was given to: that subcommand's usage, the option it
most likely meant, exit status 2 (argparse alone prints the top-level usage, which names no option)."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from hmp.__main__ import main as hmp_main
from hmp.__main__ import parser as hmp_parser
from pipeline.base.arguments import SIGPIPE_STATUS
from pipeline.cli import build_parser
from pipeline.cli import main as pipeline_main


@pytest.mark.parametrize(
    ("main", "argv", "usage", "meant"),
    [
        (
            hmp_main,
            ["evaluate", "--data", "x", "--out", "y", "--epsiodes", "2"],
            "python -m hmp evaluate",
            "--episodes",
        ),
        (pipeline_main, ["run", "helsinki", "--jbos", "2"], "python -m pipeline run", "--jobs"),
        (
            pipeline_main,
            ["export", "movingai", "helsinki", "out", "--rwa"],
            "python -m pipeline export movingai",
            "--raw",
        ),
    ],
)
def test_a_mistyped_option_is_refused_by_its_subcommand(
    main, argv: list[str], usage: str, meant: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as stopped:
        main(argv)
    err = capsys.readouterr().err
    assert stopped.value.code == 2
    assert err.startswith(f"usage: {usage} ") and f"(did you mean {meant}?)" in err


def test_no_guess_is_offered_where_nothing_is_close(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        pipeline_main(["run", "helsinki", "--frobnicate"])
    err = capsys.readouterr().err
    assert "unrecognized arguments: --frobnicate" in err and "did you mean" not in err


def subcommands(top: argparse.ArgumentParser, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every subcommand's argv prefix, subcommands within subcommands included."""
    found = []
    for action in top._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found += [(*prefix, name), *subcommands(sub, (*prefix, name))]
    return found


@pytest.mark.parametrize(
    ("main", "argv"),
    [(hmp_main, argv) for argv in subcommands(hmp_parser())]
    + [(pipeline_main, argv) for argv in subcommands(build_parser())],
)
def test_every_help_page_says_what_its_command_does(main, argv: tuple[str, ...], capsys) -> None:
    with pytest.raises(SystemExit):
        main([*argv, "--help"])
    page = capsys.readouterr().out
    description = page.split("\n\n")[1]
    assert not description.startswith(("positional arguments", "options")), page


def test_an_option_with_a_default_shows_it(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        hmp_main(["render", "--help"])
    page = " ".join(capsys.readouterr().out.split())
    assert "draw every n-th step (default: 4)" in page and "frame side in pixels (default: 600)" in page


def test_a_reader_that_stops_early_ends_the_command_quietly() -> None:
    """``python -m pipeline classes | head -1``: the pipe's reader has gone before the output is written, so
    the command exits as the shell's tools do (141, 128 + SIGPIPE), with no traceback on stderr (``hmp``
    ends through the same :func:`~pipeline.base.arguments.exit_with`)."""
    command = [sys.executable, "-m", "pipeline", "classes"]
    child = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert child.stdout is not None and child.stderr is not None
    child.stdout.close()
    stderr = child.stderr.read().decode()
    assert (child.wait(), stderr) == (SIGPIPE_STATUS, "")
