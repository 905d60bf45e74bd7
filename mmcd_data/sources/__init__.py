"""Source adapters: every kind of recording becomes the same in-memory `Recording`
(docs/data-contract.md §2.3).

    items = discover(paths, options)      # what each path holds, one item per recording
    rec = load(item, options)             # picklable arguments: ingest runs it in workers

Formats: "mcap" (our trial profile, trial_io.read_recording), "rosbag2" (a rosbag2 directory or a
bare ROS 2 .mcap as carla-ros-bridge writes it, sources/ros2.py), "coopernaut" (COOPERNAUT /
AutoCast episode folders, sources/coopernaut.py). Every problem with the data is a
`DataError(path, problem)`. No adapter reads outside the path it was given (sources/paths.py).
"""

from __future__ import annotations

from mmcd_data.sources.discover import discover
from mmcd_data.sources.options import (
    FORMAT_COOPERNAUT,
    FORMAT_MCAP,
    FORMAT_ROSBAG2,
    FORMATS,
    SourceItem,
    SourceOptions,
)
from mmcd_data.sources.paths import regular_file
from mmcd_data.trial import Recording


def load(item: SourceItem, options: SourceOptions) -> Recording:
    """Read one recording; raises DataError(path, problem)."""
    from mmcd_data.mcap.trial_io import read_recording
    from mmcd_data.sources.coopernaut import load_coopernaut
    from mmcd_data.sources.ros2 import load_ros2

    if item.fmt == FORMAT_MCAP:
        regular_file(
            item.path, item.source_root, allow_empty=False
        )  # the path rule: sources/paths.py
        return read_recording(item.path)
    if item.fmt == FORMAT_ROSBAG2:
        return load_ros2(item, options)
    if item.fmt == FORMAT_COOPERNAUT:
        return load_coopernaut(item, options)
    raise ValueError(f"unknown source format {item.fmt!r}; expected one of {', '.join(FORMATS)}")


__all__ = [
    "FORMATS",
    "FORMAT_COOPERNAUT",
    "FORMAT_MCAP",
    "FORMAT_ROSBAG2",
    "SourceItem",
    "SourceOptions",
    "discover",
    "load",
]
