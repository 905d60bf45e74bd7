"""The command line's errors and exit codes (cli/errors.py, docs/cli.md §5): 1 for a failed check or
a refused input, 2 for bad usage, 70 with the traceback for a bug, 130 for Ctrl-C; bad input is
one line, and MMCD_DEBUG=1 shows the traceback of bad input too."""

from __future__ import annotations

import pytest
import typer
from typer.testing import CliRunner

import mmcd_data.inspect.info
from cli.data import app as data_app
from cli.errors import BUG, DEBUG_ENV, REFUSED, USAGE, one_line_errors
from cli.model import app as model_app
from mmcd_data.errors import DataError, InputRefused, UserError

RAISED = {
    "user": UserError("--trials must be at least 1, got 0"),
    "data": DataError("trials/t.mcap", "frame times go backwards"),
    "refused": InputRefused("nothing ingested: 2 problem(s), first a.mcap: not an MCAP file"),
    "missing": FileNotFoundError(2, "No such file or directory", "nope.pt"),
    "denied": PermissionError(13, "Permission denied", "/root/x"),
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
    "kind, code, text",
    [
        ("user", USAGE, "--trials must be at least 1, got 0"),
        ("missing", USAGE, "[Errno 2] No such file or directory: 'nope.pt'"),
        ("denied", USAGE, "[Errno 13] Permission denied: '/root/x'"),
        ("data", REFUSED, "trials/t.mcap: frame times go backwards"),
        ("refused", REFUSED, "nothing ingested: 2 problem(s), first a.mcap: not an MCAP file"),
    ],
)
def test_bad_input_is_one_line_with_its_exit_code(kind, code, text):
    for debug in (None, "0", ""):
        result = invoke(kind, debug)
        assert result.exit_code == code and lines(result) == [f"error: {text}"], result.output


def test_the_codes_are_distinct_and_usage_is_clicks_own():
    assert len({0, REFUSED, USAGE, BUG, 130}) == 5
    res = CliRunner().invoke(data_app, ["info", "--no-such-option"])
    assert res.exit_code == USAGE == 2  # click's code for a usage error: both read the same


def test_a_bug_keeps_its_traceback_and_exits_70():
    result = invoke("bug")
    assert result.exit_code == BUG == 70
    assert "Traceback (most recent call last)" in result.output
    assert "ValueError: operands could not be broadcast together" in result.output
    assert lines(result)[-1].startswith("bug: ValueError is not an error mmcd expects")
    assert "error:" not in result.output  # not dressed up as bad input


@pytest.mark.parametrize(
    "raised, code", [(typer.Exit(REFUSED), REFUSED), (typer.BadParameter("no"), USAGE)]
)
def test_typers_own_exits_and_usage_errors_pass_through(raised, code):
    """A failed check's `typer.Exit(1)` and a usage error a command raises keep their codes."""
    app = typer.Typer()

    @app.command()
    def fail() -> None:
        with one_line_errors():
            raise raised

    res = CliRunner().invoke(app, [])
    assert res.exit_code == code and "bug:" not in res.output, res.output


def test_mmcd_debug_shows_the_traceback_of_bad_input_too():
    result = invoke("user", debug="1")
    assert result.exit_code == USAGE
    assert (
        "Traceback (most recent call last)" in result.output
        and "raise RAISED[kind]" in result.output
    )
    assert lines(result)[-1] == "error: --trials must be at least 1, got 0"


def test_an_interrupt_says_no_partial_output_was_kept():
    result = invoke("interrupt")
    assert result.exit_code == 130 and lines(result) == ["interrupted: no partial output was kept"]


# --- the codes of the real commands (their registration wraps them: cli/command.py) -------------
def test_a_bad_setting_of_a_real_command_is_a_user_error_of_one_line(tmp_path):
    """Config validation (`__post_init__`) raises UserError, so the user gets one line."""
    result = CliRunner().invoke(
        data_app, ["generate", "--out", str(tmp_path / "o"), "--accident-share", "2"]
    )
    assert result.exit_code == USAGE and lines(result) == [
        "error: accident share must lie in [0, 1], got 2.0"
    ], result.output


def test_a_dataset_path_that_is_not_there_is_bad_usage(tmp_path):
    for app, args in (
        (data_app, ["info", str(tmp_path / "nope")]),
        (data_app, ["probe", str(tmp_path / "nope")]),
        (model_app, ["eval", "--ckpt", "x.pt", "--data", str(tmp_path / "nope")]),
    ):
        res = CliRunner().invoke(app, args)
        assert res.exit_code == USAGE and lines(res) == [
            f"error: {tmp_path / 'nope'}: not a folder (no such path)"
        ], res.output


def test_a_file_that_is_not_a_trial_is_a_refused_input(tmp_path):
    (tmp_path / "t.mcap").write_bytes(b"not an MCAP file at all")
    res = CliRunner().invoke(data_app, ["show", str(tmp_path / "t.mcap"), "--out", "x.png"])
    assert res.exit_code == REFUSED and len(lines(res)) == 1, res.output
    assert lines(res)[0].startswith(f"error: {tmp_path / 't.mcap'}")


def test_a_bug_in_a_real_command_exits_70_with_its_traceback(tmp_path, monkeypatch):
    def broken(cfg):
        raise ZeroDivisionError("division by zero")

    monkeypatch.setattr(mmcd_data.inspect.info, "run", broken)
    res = CliRunner().invoke(data_app, ["info", str(tmp_path)])
    assert res.exit_code == BUG and "ZeroDivisionError: division by zero" in res.output


def test_nothing_ingested_is_a_refused_input(tmp_path):
    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "a.mcap").write_bytes(b"not an MCAP file at all")
    res = CliRunner().invoke(
        data_app, ["ingest", str(tmp_path / "src"), "--out", str(tmp_path / "ds"), "--no-progress"]
    )
    assert "nothing ingested" in res.output
    assert res.exit_code == REFUSED, res.output
