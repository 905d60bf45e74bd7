"""What a path holds, decided from what it is (docs/data-contract.md §2.3; `--format` forces one
kind):

- a directory with `metadata.yaml` → one rosbag2 recording (all its split files);
- a directory with `measurements/` or `<actor id>_LIDAR` / `_RGB` folders → one COOPERNAUT /
  AutoCast episode;
- a `.mcap` file → "rosbag2" when its header's profile is `ros2`, else our trial profile (a file
  too damaged to tell is handed to our reader, which names the damage: ingest quarantines it);
- any other directory is searched recursively for all of the above.

Discovery lists everything that looks like a recording, usable or not: an episode with an empty
`measurements/`, a bag whose files are missing, a `.mcap` symlink that leads outside the source
are items like any other, and loading them gives the quarantine entry that says why. Nothing
outside the path given is opened to decide (sources/paths.py): such a `.mcap` is not classified
by its header but handed to the reader of our profile, which refuses it by the path rule.
"""

from __future__ import annotations

import os
from pathlib import Path

from mmcd_data.errors import DataError
from mmcd_data.sources.coopernaut import MEASUREMENTS, SENSOR_DIR_RE, is_episode
from mmcd_data.sources.options import (
    FORMAT_COOPERNAUT,
    FORMAT_MCAP,
    FORMAT_ROSBAG2,
    SourceItem,
    SourceOptions,
)
from mmcd_data.sources.paths import regular_file
from mmcd_data.sources.ros2_bag import METADATA_FILE, ROS2_PROFILE, read_header_profile

_LISTING_LIMIT = 12


def _mcap_format(path: Path, forced: str | None, root: Path) -> str:
    if forced in (FORMAT_MCAP, FORMAT_ROSBAG2):
        return forced
    try:
        regular_file(path, root)
    except DataError:
        return FORMAT_MCAP  # not opened here: loading it names the problem
    return FORMAT_ROSBAG2 if read_header_profile(path) == ROS2_PROFILE else FORMAT_MCAP


def _is_bag(path: Path) -> bool:
    return (path / METADATA_FILE).is_file()


def _episodes(folder: Path) -> list[Path]:
    """Folders that look like an episode: a `measurements/` folder or an actor's sensor folder."""
    found = {p.parent for p in folder.rglob(MEASUREMENTS)}
    found |= {p.parent for p in folder.rglob("*_*") if SENSOR_DIR_RE.match(p.name) and p.is_dir()}
    return sorted(p for p in found if is_episode(p))


def _search(folder: Path, forced: str | None, root: Path) -> list[SourceItem]:
    bags = sorted(p.parent for p in folder.rglob(METADATA_FILE))
    items: list[SourceItem] = []
    if forced in (None, FORMAT_ROSBAG2):
        items += [SourceItem(str(b), FORMAT_ROSBAG2, str(root)) for b in bags]
    if forced in (None, FORMAT_COOPERNAUT):
        items += [
            SourceItem(str(e), FORMAT_COOPERNAUT, str(root))
            for e in _episodes(folder)
            if e not in bags
        ]
    if forced != FORMAT_COOPERNAUT:
        for f in sorted(folder.rglob("*.mcap")):
            if f.name.startswith(".") or any(b in f.parents for b in bags):
                # partial outputs of interrupted runs, and the files of a bag already listed
                continue
            fmt = _mcap_format(f, forced, root)
            if forced in (None, fmt):
                items.append(SourceItem(str(f), fmt, str(root)))
    return items


def _listing(folder: Path) -> str:
    names = sorted(os.listdir(folder))
    shown = ", ".join(names[:_LISTING_LIMIT]) + (
        f", … ({len(names)} entries)" if len(names) > _LISTING_LIMIT else ""
    )
    return shown or "nothing (empty folder)"


def discover_one(path: str, options: SourceOptions) -> list[SourceItem]:
    p = Path(path)
    forced = options.fmt
    if not p.exists():
        raise DataError(path, "does not exist")
    root = p.resolve()  # what the user named, symlink or not: the source root
    if p.is_file():
        if p.name == METADATA_FILE:
            return [SourceItem(str(p.parent), FORMAT_ROSBAG2, str(root.parent))]
        if p.suffix == ".mcap":
            return [SourceItem(str(p), _mcap_format(p, forced, root), str(root))]
        raise DataError(
            path,
            "not a recording: expected a .mcap file, a rosbag2 directory "
            "or a COOPERNAUT episode folder",
        )
    if not p.is_dir():
        raise DataError(path, "not a regular file or folder (a FIFO or device?)")
    if _is_bag(p) and forced in (None, FORMAT_ROSBAG2):
        return [SourceItem(str(p), FORMAT_ROSBAG2, str(root))]
    if is_episode(p) and forced in (None, FORMAT_COOPERNAUT):
        return [SourceItem(str(p), FORMAT_COOPERNAUT, str(root))]
    items = _search(p, forced, root)
    if not items:
        kinds = {
            None: "MCAP trial, rosbag2 directory (metadata.yaml) "
            "or COOPERNAUT episode (measurements/)",
            FORMAT_MCAP: "MCAP trial",
            FORMAT_ROSBAG2: "rosbag2 directory or ROS 2 .mcap",
            FORMAT_COOPERNAUT: "COOPERNAUT episode (measurements/ or <actor>_LIDAR folders)",
        }
        raise DataError(path, f"no {kinds[forced]} found; it holds: {_listing(p)}")
    return items


def discover(paths: list[str], options: SourceOptions) -> list[SourceItem]:
    """One item per recording under `paths`, sorted and without duplicates. Raises DataError for
    a path that holds nothing known (the message lists what was found)."""
    seen: dict[str, SourceItem] = {}
    for path in paths:
        for item in discover_one(str(path), options):
            seen.setdefault(os.path.abspath(item.path), item)
    return sorted(seen.values(), key=lambda i: i.path)
