"""`mmcd-data info DATASET`: a table of what a dataset holds, read from its manifests only.

Per scenario: trials, frames, share of brake frames, mean agents per frame and sample bytes;
then each case folder present with its train / test sizes. Nothing is re-hashed here: that is
`mmcd-data verify`. An s3:// dataset is read from its local copy (docs/data-contract.md §5) and
named by its URL.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from mmcd_data import schema
from mmcd_data.dataset import manifest
from mmcd_data.dataset.card import human
from mmcd_data.errors import UserError
from mmcd_data.io import object_store
from mmcd_data.split import pins
from mmcd_data.split.pins import SPLIT_PIN_FILE as PIN_FILE


@dataclass(frozen=True)
class InfoConfig:
    dataset: Path | str  # a folder, or an s3:// URL


def scenario_rows(rows: Iterable[Mapping]) -> list[dict]:
    """One summary per scenario, plus a final 'all' line."""
    groups: dict[str, list[Mapping]] = defaultdict(list)
    for r in rows:
        groups[r["scenario"]].append(r)
    out = [_summarise(name, group) for name, group in sorted(groups.items())]
    if len(out) != 1:
        out.append(_summarise("all", [r for g in groups.values() for r in g]))
    return out


def _summarise(name: str, rows: list[Mapping]) -> dict:
    frames = len(rows)
    return {
        "scenario": name,
        "trials": len({r["trial_id"] for r in rows}),
        "frames": frames,
        "brake_share": sum(int(r["brake"]) for r in rows) / frames if frames else 0.0,
        "agents_per_frame": sum(len(r["agents"]) for r in rows) / frames if frames else 0.0,
        "bytes": sum(sum(dict(r["sizes"]).values()) for r in rows),
    }


def case_rows(root: Path) -> list[dict]:
    """Per case folder under cases/: trials, frames and bytes of each split."""
    folder = root / schema.CASES_DIR
    out = []
    found = (
        sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith("."))
        if folder.is_dir()
        else []
    )
    for case_dir in found:
        path = case_dir / schema.MANIFEST
        if not path.is_file():
            out.append({"case": case_dir.name, "missing": True})
            continue
        by_split: dict[str, list[Mapping]] = defaultdict(list)
        for r in manifest.read_manifest(path):
            by_split[r["shard"].split("/", 1)[0]].append(r)
        line: dict = {"case": case_dir.name}
        for split in schema.SPLITS:
            rows = by_split.get(split, [])
            line[split] = {
                "trials": len({r["trial_id"] for r in rows}),
                "frames": len(rows),
                "bytes": sum(sum(dict(r["sizes"]).values()) for r in rows),
            }
        out.append(line)
    return out


def _table(header: list[str], lines: list[list[str]]) -> str:
    widths = [
        max(len(h), *(len(row[i]) for row in lines)) if lines else len(h)
        for i, h in enumerate(header)
    ]

    def fmt(cells: list[str]) -> str:  # first column left-aligned, numbers right-aligned
        return "  ".join(
            c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths))
        )

    return "\n".join([fmt(header), fmt(["-" * w for w in widths]), *(fmt(row) for row in lines)])


def dataset_notes(root: Path) -> list[str]:
    """The quarantine count and the split pin, when the dataset has them."""
    notes = []
    quarantine = root / schema.QUARANTINE
    if quarantine.is_file():
        n = sum(1 for line in quarantine.read_text(encoding="utf-8").splitlines() if line.strip())
        notes.append(f"quarantined: {n} entr{'y' if n == 1 else 'ies'} in {schema.QUARANTINE}")
    pin = root / PIN_FILE
    if pin.is_file():
        try:
            p = pins.read(pin, pins.SPLIT_FORMAT)
            notes.append(
                f"split pinned in {PIN_FILE}: seed {p.get('seed')}, {p.get('train')} train / "
                f"{p.get('test')} test trials"
            )
        except UserError:
            notes.append(f"split pin {PIN_FILE} is unreadable")
    return notes


def format_info(
    root: Path, scenarios: list[dict], case_lines: list[dict], named: str | None = None
) -> str:
    """The report of the local folder `root`, headed by `named` (the URL it was read from)."""
    text = [f"dataset {named or root}", *dataset_notes(root), ""]
    text.append(
        _table(
            ["scenario", "trials", "frames", "brake", "agents/frame", "bytes"],
            [
                [
                    s["scenario"],
                    str(s["trials"]),
                    str(s["frames"]),
                    f"{s['brake_share']:.1%}",
                    f"{s['agents_per_frame']:.2f}",
                    human(s["bytes"]),
                ]
                for s in scenarios
            ],
        )
    )
    text.append("")
    if not case_lines:
        text.append("cases: none built (mmcd-data split DATASET --case A|B|C|D [--solo] | --all)")
        return "\n".join(text)
    lines = []
    for c in case_lines:
        if c.get("missing"):
            lines.append([c["case"], "no manifest", "", "", ""])
            continue
        tr, te = c["train"], c["test"]
        lines.append(
            [
                c["case"],
                f"{tr['trials']} / {te['trials']}",
                f"{tr['frames']} / {te['frames']}",
                human(tr["bytes"]),
                human(te["bytes"]),
            ]
        )
    text.append(
        _table(
            ["case", "trials train/test", "frames train/test", "train bytes", "test bytes"], lines
        )
    )
    return "\n".join(text)


def run(cfg: InfoConfig) -> str:
    # a URL: the cache's copy, which `materialise` has checked is complete (its manifest object)
    root = object_store.readable_folder(cfg.dataset)
    path = root / schema.MANIFEST
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no manifest; is {root} a dataset made by `mmcd-data ingest`?"
        )
    rows = manifest.read_manifest(path)
    text = format_info(root, scenario_rows(rows), case_rows(root), str(cfg.dataset))
    print(text)
    return text
