"""The one writer of Markdown tables, for every report and bench: a header, its alignment row and
rows of cells the caller has already formatted (`mmcd_data.report.missing` for a figure that was
not measured). Every table the toolkit writes (the dataset cards, results.md, stress.md, drive.md)
has this exact byte layout, so a regenerated report diffs clean against an earlier one.
"""

from __future__ import annotations

from collections.abc import Iterable


def row(cells: Iterable[object]) -> str:
    """`| a | b |`; a cell is printed with `str`, so it is formatted before it gets here. A row
    may hold fewer cells than the header (a run that did not run says why in one cell)."""
    return "| " + " | ".join(str(c) for c in cells) + " |"


def rule(columns: int) -> str:
    """The alignment row under a header of `columns` cells (left-aligned, Markdown's default)."""
    return "|" + "---|" * columns


def label_row(label: str, columns: int) -> str:
    """A row that only labels the rows below it (a block of the paper's Table II): `label` in the
    first cell, the others empty."""
    return f"| {label} |" + " |" * (columns - 1)


def table(header: list[str], rows: Iterable[Iterable[object]] = ()) -> list[str]:
    """The table's lines: header, alignment row, then one line per row. A row given as a `str`
    is a line built already (`label_row`)."""
    return [
        row(header),
        rule(len(header)),
        *(r if isinstance(r, str) else row(r) for r in rows),
    ]


def text(header: list[str], rows: Iterable[Iterable[object]] = ()) -> str:
    """`table` as one string, its lines joined, no newline after the last."""
    return "\n".join(table(header, rows))
