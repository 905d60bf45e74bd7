"""What ingest tells a source adapter, and what discovery hands back."""

from __future__ import annotations

from dataclasses import dataclass, field

from mmcd_data import schema
from mmcd_data.errors import UserError

FORMAT_MCAP = "mcap"  # our trial profile (docs/data-contract.md §2.1)
FORMAT_ROSBAG2 = "rosbag2"  # rosbag2 directory or bare ROS 2 .mcap (carla-ros-bridge)
FORMAT_COOPERNAUT = "coopernaut"  # COOPERNAUT / AutoCast episode folder
FORMATS = (FORMAT_MCAP, FORMAT_ROSBAG2, FORMAT_COOPERNAUT)


@dataclass(frozen=True)
class SourceOptions:
    fmt: str | None = None  # force "mcap" | "rosbag2" | "coopernaut"
    topic_map: str | None = (
        None  # TOML overriding ego role, topic → (agent, modality), brake threshold
    )
    brake_threshold: float = schema.DEFAULT_BRAKE_THRESHOLD
    scenario: str | None = None  # scenario name for sources that lack one

    def __post_init__(self) -> None:
        if self.fmt is not None and self.fmt not in FORMATS:
            raise UserError(
                f"unknown source format {self.fmt!r}; expected one of {', '.join(FORMATS)}"
            )


@dataclass(frozen=True)
class SourceItem:
    path: str  # file or folder of ONE recording / trial
    fmt: str
    # the path given on the command line that holds it: nothing outside it is read
    # (sources/paths.py); None: the recording's own path
    root: str | None = field(default=None, compare=False)

    @property
    def source_root(self) -> str:
        return self.root or self.path
