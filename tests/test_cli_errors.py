"""The command line's errors (cli/errors.py): bad input is one line and exit code 2, a bug keeps
its traceback, and MMCD_DEBUG=1 shows the traceback of bad input too."""

from __future__ import annotations

import pytest
import typer
from typer.testing import CliRunner

from cli.data import app as data_app
from cli.errors import DEBUG_ENV, one_line_errors
from mmcd_data.errors import DataError, UserError

RAISED = {
    "user": UserError("--trials must be at least 1, got 0"),
    "data": DataError("trials/t.mcap", "frame times go backwards"),
    "missing": FileNotFoundError(2, "No such file or directory", "nope.pt"),
    "bug": ValueError("operands could not be broadcast together"),
    "interrupt": KeyboardInterrupt(),
}


def invoke(kind: str, debug: str | None = None):
    app = typer.Typer()

    @app.command()
    def fail() -> None:
        with one_line_errors():
            raise RAISED[kind]

    env = {} if debug is None else {DEBUG_ENV: debug}
    return CliRunner().invoke(app, [], env=env)


def lines(result) -> list[str]:
    return [ln for ln in result.output.splitlines() if ln.strip()]


@pytest.mark.parametrize(
    "kind, text",
    [
        ("user", "--trials must be at least 1, got 0"),
        ("data", "trials/t.mcap: frame times go backwards"),
        ("missing", "[Errno 2] No such file or directory: 'nope.pt'"),
    ],
)
def test_bad_input_is_one_line_and_exit_code_2(kind, text):
    for debug in (None, "0", ""):
        result = invoke(kind, debug)
        assert result.exit_code == 2 and lines(result) == [f"error: {text}"], result.output


def test_a_bug_is_not_hidden_behind_one_line():
    result = invoke("bug")
    assert result.exit_code == 1 and isinstance(result.exception, ValueError)
    assert "error:" not in result.output  # the traceback is Python's, not a line of ours


def test_mmcd_debug_shows_the_traceback_of_bad_input_too():
    result = invoke("user", debug="1")
    assert result.exit_code == 2
    assert (
        "Traceback (most recent call last)" in result.output
        and "raise RAISED[kind]" in result.output
    )
    assert lines(result)[-1] == "error: --trials must be at least 1, got 0"


def test_an_interrupt_says_no_partial_output_was_kept():
    result = invoke("interrupt")
    assert result.exit_code == 130 and lines(result) == ["interrupted: no partial output was kept"]


def test_a_bad_setting_of_a_real_command_is_a_user_error_of_one_line(tmp_path):
    """Config validation (`__post_init__`) raises UserError, so the user gets one line."""
    result = CliRunner().invoke(
        data_app, ["generate", "--out", str(tmp_path / "o"), "--accident-share", "2"]
    )
    assert result.exit_code == 2 and lines(result) == [
        "error: accident share must lie in [0, 1], got 2.0"
    ], result.output
