"""The README's results table and BENCHMARKS.md's summary give each headline figure the same
value: the README's table is taken from the summary (keyed by the figure's name, its first
column), it covers every model the summary names, and the summary lists each figure once, so
editing a figure in one file only fails here."""

from __future__ import annotations

import re

import pytest
from support import REPO

README = REPO / "README.md"
BENCHMARKS = REPO / "BENCHMARKS.md"
# The rows about one model start with its name; the README must carry each of them.
MODELS = ("Case C teacher", "Case D KD student", "Case A baseline", "C-solo")


def table_after(text: str, heading: str) -> list[list[str]]:
    """The cells of the first table below `heading` (a markdown heading line), header row and
    separator row left out."""
    m = re.search(rf"^{re.escape(heading)}\n(.*?)(?=^#{{1,6}} |\Z)", text, re.MULTILINE | re.DOTALL)
    assert m, f"no section {heading!r}"
    rows = [line for line in m.group(1).splitlines() if line.startswith("|")]
    assert len(rows) > 2, f"no table below {heading!r}"
    return [[cell.strip() for cell in row.strip().strip("|").split(" | ")] for row in rows[2:]]


def figures(rows: list[list[str]]) -> dict[str, str]:
    """figure name → value (the first two columns); a name given twice is an error."""
    out: dict[str, str] = {}
    for row in rows:
        name, value = row[0], row[1]
        assert name not in out, f"figure listed twice: {name!r}"
        out[name] = value
    return out


def disagreements(readme: dict[str, str], summary: dict[str, str]) -> list[str]:
    """What the README says that the summary does not: a figure it lacks, a value it differs in,
    a model of the summary the README leaves out."""
    bad = [f"{name}: not in BENCHMARKS' summary" for name in readme if name not in summary]
    bad += [
        f"{name}: README {value!r}, BENCHMARKS {summary[name]!r}"
        for name, value in readme.items()
        if name in summary and summary[name] != value
    ]
    bad += [
        f"{name}: a model row of BENCHMARKS' summary missing from the README"
        for name in summary
        if name.startswith(MODELS) and name not in readme
    ]
    return bad


def test_the_checker_finds_a_figure_edited_in_one_file_only():
    summary_text = (
        "## Summary\n\n| figure | value | command | commit | machine |\n|---|---|---|---|---|\n"
        "| Case C teacher: test ADR / IR | 0.940 / 0.883 | `main_job.sh` | d44587c | VM |\n"
        "| C-solo: test ADR / IR | 0.279 / 0.723 | `main_job.sh` | d44587c | VM |\n"
        "| test suite | 839 passed | `test.sh` | db8de93 | VM |\n"
    )
    readme_text = (
        "## Results\n\n| figure | value | commit |\n|---|---|---|\n"
        "| Case C teacher: test ADR / IR | 0.941 / 0.883 | d44587c |\n"
        "| test suite | 839 passed | db8de93 |\n"
        "| generator | 105 | 70dafda |\n"
    )
    summary = figures(table_after(summary_text, "## Summary"))
    readme = figures(table_after(readme_text, "## Results"))
    assert summary["test suite"] == "839 passed" and len(summary) == 3
    assert disagreements(readme, summary) == [
        "generator: not in BENCHMARKS' summary",
        "Case C teacher: test ADR / IR: README '0.941 / 0.883', BENCHMARKS '0.940 / 0.883'",
        "C-solo: test ADR / IR: a model row of BENCHMARKS' summary missing from the README",
    ]
    assert disagreements(summary, summary) == []
    twice = summary_text + "| test suite | 840 passed | `test.sh` | x | VM |\n"
    with pytest.raises(AssertionError, match="listed twice: 'test suite'"):
        figures(table_after(twice, "## Summary"))


def test_the_summary_lists_each_headline_figure_once_with_its_command_commit_and_machine():
    rows = table_after(BENCHMARKS.read_text(), "## Summary")
    summary = figures(rows)
    assert len(summary) >= 10
    for row in rows:
        assert len(row) == 5 and all(row), (
            f"a summary row without command, commit or machine: {row}"
        )
        assert re.fullmatch(r"[0-9a-f]{7}", row[3]), f"{row[0]}: commit {row[3]!r}"
    for model in MODELS:
        assert any(name.startswith(model) for name in summary), f"no summary row for {model}"


def test_the_readme_gives_each_headline_figure_the_value_of_benchmarks():
    summary = figures(table_after(BENCHMARKS.read_text(), "## Summary"))
    readme = figures(table_after(README.read_text(), "## Results"))
    assert disagreements(readme, summary) == []
