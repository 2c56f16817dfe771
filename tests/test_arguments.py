"""A mistyped option is refused by the subcommand it was given to: that subcommand's usage, the option it
most likely meant, exit status 2 (argparse alone prints the top-level usage, which names no option)."""

from __future__ import annotations

import pytest

from hmp.__main__ import main as hmp_main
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
