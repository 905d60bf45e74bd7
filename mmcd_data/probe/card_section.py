"""The `## Probe` section of a dataset card (mmcd_data.dataset.card): the learnability probe's ADR
/ IR per scenario (mmcd_data.probe.learnability), rendered from `probe.json` and parsed back from
the
card.

The section is spliced into an existing card: it replaces an earlier `## Probe` section, else it
goes before `## Limitations`, else at the end, so re-running the probe never duplicates it and
the rest of the card stays as its writer made it.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path

from mmcd_data.io.atomic import write_text
from mmcd_data.report import markdown as md
from mmcd_data.report.missing import MISSING, format_figure

HEADING = "## Probe"
COLUMNS = {
    "oracle": "oracle",
    "lidar_ego": "LiDAR ego",
    "lidar_collab": "LiDAR collab",
    "rgb_ego": "RGB ego",
    "rgb_collab": "RGB collab",
    "rgb_boxes": "RGB boxes (ideal)",
}
FIXED = ["scenario", "test frames", "brake frames", "drive share"]
ALL_ROW = "all"
# What `parse` reads as not measured: the one mark, and the em dash of cards written before the
# toolkit printed one mark in every report.
READ_AS_MISSING = (MISSING, "—")


def cell(metrics: Mapping) -> str:
    if metrics.get("adr") is None and metrics.get("ir") is None:
        return MISSING
    return " / ".join(format_figure(metrics.get(k)) for k in ("adr", "ir"))


def render(result: Mapping) -> str:
    """The Markdown section for a probe result (the dict `probe.run` returns and writes)."""
    rows = [*result["scenarios"].items(), (ALL_ROW, result["all"])]
    lines = []
    for name, entry in rows:
        test = entry["test"]
        share = format_figure(test.get("drive_share"))
        lines.append(
            [
                name,
                test["frames"],
                test["brake_frames"],
                share,
                *(cell(entry["probes"][p]) for p in COLUMNS),
            ]
        )
    skipped = sorted(
        {
            f"`{p}`: {m['skipped']}"
            for _, e in rows[:-1]
            for p, m in e["probes"].items()
            if m.get("skipped")
        }
    )
    text = [
        HEADING,
        "",
        "How learnable the brake label is from each input (`mmcd-data probe`, seed "
        f"{result['seed']}; figures in `probe.json`): small standard classifiers trained per "
        f"scenario on the `train` split of case `{result['case']}` and scored on its `test` split "
        "(split by trial). Each cell is ADR / IR: recall of brake frames / accuracy. The drive "
        "share is the IR of never braking. `oracle` sees the hazard actor's true state relative to "
        "the ego (perfect perception); `LiDAR` a bird's-eye occupancy grid of above-ground returns "
        "in the ego frame, `RGB` coarse front-camera grids, each of the ego alone or of the ego "
        "and its collaborators: the gap between the two is what collaboration carries.",
        "",
        md.text(FIXED + [f"{label} ADR / IR" for label in COLUMNS.values()], lines),
    ]
    if skipped:
        text += ["", "Not run: " + "; ".join(skipped) + "."]
    return "\n".join(text) + "\n"


def parse(card_text: str) -> dict[str, dict]:
    """Read the section's table back: {scenario: {"test_frames", "brake_frames", "drive_share",
    probe: {"adr", "ir"} or None}}. Raises ValueError if the card has no well-formed section."""
    section = _section(card_text)
    if section is None:
        raise ValueError(f"no {HEADING!r} section in the card")
    table_lines = [ln for ln in section.splitlines() if ln.startswith("|")]
    if len(table_lines) < 2:
        raise ValueError(f"the {HEADING!r} section has no table")
    header = _cells(table_lines[0])
    expected = FIXED + [f"{label} ADR / IR" for label in COLUMNS.values()]
    if header != expected:
        raise ValueError(f"the {HEADING!r} table has columns {header}, expected {expected}")
    out = {}
    for line in table_lines[2:]:
        cells = _cells(line)
        if len(cells) != len(expected):
            raise ValueError(f"the {HEADING!r} table has a row of {len(cells)} cells: {line!r}")
        out[cells[0]] = {
            "test_frames": int(cells[1]),
            "brake_frames": int(cells[2]),
            "drive_share": _number(cells[3]),
            **{p: _pair(c) for p, c in zip(COLUMNS, cells[4:])},
        }
    return out


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def _number(text: str) -> float | None:
    return None if text in READ_AS_MISSING else float(text)


def _pair(text: str) -> dict | None:
    if text in READ_AS_MISSING:
        return None
    adr, ir = (part.strip() for part in text.split("/"))
    return {"adr": _number(adr), "ir": _number(ir)}


_HEADING_RE = re.compile(r"^## .*$", re.MULTILINE)


def _section(text: str) -> str | None:
    start = text.find("\n" + HEADING + "\n")
    if start < 0:
        return None
    start += 1
    nxt = _HEADING_RE.search(text, start + len(HEADING))
    return text[start : nxt.start() if nxt else len(text)]


def splice(card_text: str, section: str) -> str:
    """`card_text` with `section` in place of its Probe section, else before Limitations, else
    appended."""
    old = _section(card_text)
    if old is not None:
        at = card_text.index(old)
        rest = card_text[at + len(old) :]
        return card_text[:at] + section + ("\n" + rest if rest else "")
    at = card_text.find("\n## Limitations\n")
    if at >= 0:
        return card_text[: at + 1] + section + "\n" + card_text[at + 1 :]
    return card_text.rstrip("\n") + "\n\n" + section


def write_probe_section(card_path: str | os.PathLike, result: Mapping) -> None:
    """Splice the probe section into the card at `card_path` (atomically); a missing card is left
    missing."""
    path = Path(card_path)
    if not path.exists():
        return
    write_text(path, splice(path.read_text(encoding="utf-8"), render(result)))
