"""What a path holds, decided from what it is (DESIGN §3 sources; `--format` forces one kind):

- a directory with `metadata.yaml` → one rosbag2 recording (all its split files);
- a directory with `measurements/*.json` → one COOPERNAUT / AutoCast episode;
- a `.mcap` file → "rosbag2" when its header's profile is `ros2`, else our trial profile (a file
  too damaged to tell is handed to our reader, which names the damage: ingest quarantines it);
- any other directory is searched recursively for all of the above.
"""

from __future__ import annotations

import os
from pathlib import Path

from mmcd_data.errors import DataError
from mmcd_data.sources.coopernaut import MEASUREMENTS, is_episode
from mmcd_data.sources.options import FORMAT_COOPERNAUT, FORMAT_MCAP, FORMAT_ROSBAG2, SourceItem, SourceOptions
from mmcd_data.sources.ros2_bag import METADATA_FILE, ROS2_PROFILE, read_header_profile

_LISTING_LIMIT = 12


def _mcap_format(path: Path, forced: str | None) -> str:
    if forced in (FORMAT_MCAP, FORMAT_ROSBAG2):
        return forced
    return FORMAT_ROSBAG2 if read_header_profile(path) == ROS2_PROFILE else FORMAT_MCAP


def _is_bag(path: Path) -> bool:
    return (path / METADATA_FILE).is_file()


def _search(folder: Path, forced: str | None) -> list[SourceItem]:
    bags = sorted(p.parent for p in folder.rglob(METADATA_FILE))
    episodes = sorted(p.parent for p in folder.rglob(MEASUREMENTS) if is_episode(p.parent))
    items: list[SourceItem] = []
    if forced in (None, FORMAT_ROSBAG2):
        items += [SourceItem(str(b), FORMAT_ROSBAG2) for b in bags]
    if forced in (None, FORMAT_COOPERNAUT):
        items += [SourceItem(str(e), FORMAT_COOPERNAUT) for e in episodes]
    if forced != FORMAT_COOPERNAUT:
        for f in sorted(folder.rglob("*.mcap")):
            if f.name.startswith(".") or any(b in f.parents for b in bags):
                continue  # partial outputs of interrupted runs, and the files of a bag already listed
            fmt = _mcap_format(f, forced)
            if forced in (None, fmt):
                items.append(SourceItem(str(f), fmt))
    return items


def _listing(folder: Path) -> str:
    names = sorted(os.listdir(folder))
    shown = ", ".join(names[:_LISTING_LIMIT]) + (f", … ({len(names)} entries)" if len(names) > _LISTING_LIMIT else "")
    return shown or "nothing (empty folder)"


def discover_one(path: str, options: SourceOptions) -> list[SourceItem]:
    p = Path(path)
    forced = options.fmt
    if not p.exists():
        raise DataError(path, "does not exist")
    if p.is_file():
        if p.name == METADATA_FILE:
            return [SourceItem(str(p.parent), FORMAT_ROSBAG2)]
        if p.suffix == ".mcap":
            return [SourceItem(str(p), _mcap_format(p, forced))]
        raise DataError(path, "not a recording: expected a .mcap file, a rosbag2 directory or a COOPERNAUT episode folder")
    if _is_bag(p) and forced in (None, FORMAT_ROSBAG2):
        return [SourceItem(str(p), FORMAT_ROSBAG2)]
    if is_episode(p) and forced in (None, FORMAT_COOPERNAUT):
        return [SourceItem(str(p), FORMAT_COOPERNAUT)]
    items = _search(p, forced)
    if not items:
        kinds = {None: "MCAP trial, rosbag2 directory (metadata.yaml) or COOPERNAUT episode (measurements/*.json)",
                 FORMAT_MCAP: "MCAP trial", FORMAT_ROSBAG2: "rosbag2 directory or ROS 2 .mcap",
                 FORMAT_COOPERNAUT: "COOPERNAUT episode (measurements/*.json)"}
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
