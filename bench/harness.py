"""What every bench shares (`python bench/NAME.py`, a sibling import as the benches run from
bench/): its command line, its Markdown tables and its last line, one JSON object of its figures
(what BENCHMARKS.md quotes and a script reads back).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable
from pathlib import Path

from mmcd_data.report import markdown


def parser(
    doc: str | None, *, quick: str | None = None, out: str | None = None
) -> argparse.ArgumentParser:
    """The bench's command line, described by its docstring's first paragraph; with `quick`, a
    `--quick` switch whose help says what the quick run leaves out; with `out`, a required
    `--out` folder whose help says what goes there."""
    p = argparse.ArgumentParser(description=(doc or "").split("\n\n")[0])
    if quick is not None:
        p.add_argument("--quick", action="store_true", help=quick)
    if out is not None:
        p.add_argument("--out", type=Path, required=True, help=out)
    return p


def print_header(header: list[str]) -> None:
    """A table's header and alignment row, for a bench that prints its rows as they come."""
    print(markdown.row(header))
    print(markdown.rule(len(header)), flush=True)


def print_row(cells: Iterable[object]) -> None:
    print(markdown.row(cells), flush=True)


def print_table(header: list[str], rows: Iterable[Iterable[object]]) -> None:
    print_header(header)
    for cells in rows:
        print_row(cells)


def finish(figures: object) -> None:
    """The bench's last line: its figures as one JSON line, keys sorted."""
    print(json.dumps(figures, sort_keys=True), flush=True)
