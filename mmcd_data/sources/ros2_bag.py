"""Reading a ROS 2 recording as one time-ordered message stream: a rosbag2 directory
(`metadata.yaml` listing one or more `.mcap` files, storage `mcap`) or a bare ROS 2 `.mcap`.

A bag split over several files is read as one recording: each file is read in log-time order
(through its index, CRCs validated) and the files are merged by log time (`merge_messages`).
"""

from __future__ import annotations

import heapq
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import yaml
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema

from mmcd_data.errors import DataError
from mmcd_data.mcap.reader import describe_read_error
from mmcd_data.sources.paths import read_bytes, regular_file

METADATA_FILE = "metadata.yaml"
ROS2_PROFILE = "ros2"


@dataclass(frozen=True)
class BagMessage:
    topic: str
    schema: Schema | None
    channel: Channel
    message: Message
    file_index: int


def bag_files(path: str | os.PathLike, root: str | os.PathLike | None = None) -> list[str]:
    """The .mcap files of a recording, in the order the bag lists them; each must be a regular
    file inside `root` (default: the recording itself), sources/paths.py."""
    path = Path(path)
    root = path if root is None else root
    if not path.is_dir():
        regular_file(path, root, allow_empty=False)
        return [str(path)]
    meta_path = path / METADATA_FILE
    try:
        info = yaml.safe_load(read_bytes(meta_path, root))["rosbag2_bagfile_information"]
    except (UnicodeDecodeError, yaml.YAMLError, KeyError, TypeError) as e:
        raise DataError(
            meta_path, f"not a readable rosbag2 metadata file ({type(e).__name__}: {e})"
        ) from None
    storage = info.get("storage_identifier", "")
    if storage != "mcap":
        raise DataError(meta_path, f"rosbag2 storage {storage!r} is not supported (only 'mcap')")
    names = info.get("relative_file_paths") or []
    files = [path / n for n in names]
    missing = [str(f) for f in files if not f.exists() and not f.is_symlink()]
    if not files or missing:
        raise DataError(
            meta_path, f"bag lists files that are not there: {', '.join(missing) or 'none listed'}"
        )
    for f in files:
        regular_file(f, root, allow_empty=False)
    return [str(f) for f in files]


def read_header_profile(path: str | os.PathLike) -> str | None:
    """The MCAP header's profile, or None when the file is not a readable MCAP."""
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_header().profile
    except Exception:  # any failure here means "not an MCAP we can classify"
        return None


def topic_types(files: list[str]) -> dict[str, str]:
    """topic → schema name across the files (from their summaries, or a scan if one lacks it)."""
    out: dict[str, str] = {}
    for path in files:
        for channel, schema in _channels(path):
            out.setdefault(channel.topic, schema.name if schema else "")
    return out


def _channels(path: str) -> list[tuple[Channel, Schema | None]]:
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            if summary is None:
                raise ValueError("no summary section (file not finished?)")
            return [(c, summary.schemas.get(c.schema_id)) for c in summary.channels.values()]
    except DataError:
        raise
    except Exception as e:
        raise DataError(path, describe_read_error(e)) from None


def _iter_file(path: str, index: int, topics: set[str] | None) -> Iterator[BagMessage]:
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            for schema, channel, message in reader.iter_messages(
                topics=sorted(topics) if topics is not None else None, log_time_order=True
            ):
                yield BagMessage(channel.topic, schema, channel, message, index)
    except DataError:
        raise
    except Exception as e:
        raise DataError(path, describe_read_error(e)) from None


def merge_messages(files: list[str], topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
    """Messages of all files in log-time order (ties: earlier file first, then file order)."""
    wanted = set(topics) if topics is not None else None
    streams = [_iter_file(p, i, wanted) for i, p in enumerate(files)]
    yield from heapq.merge(*streams, key=lambda m: (m.message.log_time, m.file_index))
