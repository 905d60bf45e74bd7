"""Progress bars on stderr, one switch for every long command (docs/cli.md §4).

`--progress/--no-progress` changes what a command prints, never what it computes, so it is not a
field of the commands' frozen configs: the command line sets this switch around `run(cfg)` and
every bar of the libraries (`bar`) obeys it. Left unset (a library call, a test, a command given
neither flag) a bar is drawn only when stderr is a terminal, tqdm's own rule, so a log file or a
CI job gets no carriage-return noise.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterable, Iterator
from typing import Any

from tqdm import tqdm

_shown: bool | None = None  # None: when stderr is a terminal


@contextlib.contextmanager
def shown(on: bool | None) -> Iterator[None]:
    """Bars on (True), off (False) or on a terminal only (None) while the block runs."""
    global _shown
    before, _shown = _shown, on
    try:
        yield
    finally:
        _shown = before


def enabled() -> bool:
    """Whether a bar is drawn now: the switch, else whether stderr is a terminal. Generate and
    ingest take it into their configs, whose worker pools draw their own bars."""
    if _shown is not None:
        return _shown
    isatty = getattr(sys.stderr, "isatty", None)
    return bool(isatty and isatty())


def bar(
    iterable: Iterable[Any] | None = None,
    *,
    desc: str | None,
    unit: str,
    total: int | None = None,
    leave: bool = False,
    here: bool = True,
    on: bool | None = None,
) -> tqdm:
    """A tqdm bar on stderr, the one every long command draws. Around an iterable it ticks once
    per item, after the loop's body has handled it, and closes however the loop ends; that is
    also the bar around an engine map (`mmcd_data.io.engine`), whose results are a generator:
    `bar(map_unordered(...), total=len(items), ...)`. Without one, `update()` it and close it.

    It obeys the switch, or `on` where a command's config carries its own (generate and ingest
    take `progress` into their configs for their worker pools); `here=False` draws none (e.g. on
    a rank that is not the main one); `leave=False` clears it when done, so the command's result
    lines are what stays on the screen."""
    shown_now = enabled() if on is None else on
    return tqdm(
        iterable, total=total, desc=desc, unit=unit, leave=leave, disable=not (here and shown_now)
    )
