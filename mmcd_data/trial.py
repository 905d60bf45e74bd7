"""The in-memory trial every source produces and every writer consumes.

Two shapes:
- `Recording`: what a source reads, stream by stream, each on its own clock
  (docs/data-contract.md §1). Adapters (our MCAP, rosbag2, COOPERNAUT folders) return one; nothing
  is synchronised yet.
- `Trial`: synchronised frames at the ego LiDAR rate, what `trial_io.write_trial` records and what
  the WebDataset writer turns into samples. The generator builds a `Trial` directly.

All poses are 4×4 float64 homogeneous transforms in the right-handed ISO 8855 frame (x forward,
y left, z up, metres). `pose` maps base_link → world; a mount maps sensor → base_link.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mmcd_data import schema


@dataclass(frozen=True)
class TrialInfo:
    """The `mmcd.trial` MCAP metadata record (docs/data-contract.md §2.2)."""

    scenario: str
    trial_id: str
    seed: int | None
    source: str  # "mmcd-sim", "mcap", "rosbag2", "coopernaut"
    origin: str  # generator version, or the path / name of the recording it came from
    rate_hz: float = schema.DEFAULT_RATE_HZ
    comm_range_m: float = schema.DEFAULT_COMM_RANGE_M

    def __post_init__(self) -> None:
        if not schema.TRIAL_ID_RE.match(self.trial_id):
            raise ValueError(
                f"trial_id {self.trial_id!r} must use letters, digits, '-' and '_' only"
            )

    def as_metadata(self) -> dict[str, str]:
        """MCAP metadata values are strings."""
        return {
            k: "" if getattr(self, k) is None else str(getattr(self, k))
            for k in schema.TRIAL_METADATA_KEYS
        }

    @classmethod
    def from_metadata(cls, md: dict[str, str]) -> TrialInfo:
        missing = [k for k in ("scenario", "trial_id") if not md.get(k)]
        if missing:
            raise ValueError(f"mmcd.trial metadata lacks {', '.join(missing)}")
        return cls(
            scenario=md["scenario"],
            trial_id=md["trial_id"],
            seed=int(md["seed"]) if md.get("seed") else None,
            source=md.get("source", "mcap"),
            origin=md.get("origin", ""),
            rate_hz=float(md.get("rate_hz") or schema.DEFAULT_RATE_HZ),
            comm_range_m=float(md.get("comm_range_m") or schema.DEFAULT_COMM_RANGE_M),
        )


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole camera (foxglove.CameraCalibration, no distortion)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)


@dataclass
class AgentFrame:
    """One agent's observation at one synchronised frame."""

    pose: np.ndarray  # (4, 4) float64, base_link → world
    speed: float  # m/s
    rgb_jpeg: bytes | None = None  # front camera, JPEG bytes as recorded
    lidar: np.ndarray | None = None  # (N, 4) float32 x, y, z, intensity in the LiDAR frame
    # (H, W) uint16 depth in mm registered to the front camera (schema.DEPTH_ENCODING), if recorded
    depth_mm: np.ndarray | None = None
    t_ns: dict[str, int] = field(default_factory=dict)  # source time of each matched stream


@dataclass
class Frame:
    index: int
    t_ns: int  # ego LiDAR time
    agents: dict[str, AgentFrame]  # always holds schema.EGO
    action: dict[str, Any]  # brake (0/1), throttle, steer, speed, brake_raw, + source extras
    hazard: dict[str, Any] | None = (
        None  # {"actor": id, "agents": {agent: {"lidar_returns", "pixels"}}}
    )
    actors: dict[str, Any] | None = None  # ground-truth boxes, schema.TOPIC_ACTORS


@dataclass
class Trial:
    info: TrialInfo
    frames: list[Frame]
    cameras: dict[str, CameraIntrinsics]  # per agent
    lidar_mounts: dict[str, np.ndarray]  # per agent, (4, 4) LiDAR → base_link
    camera_mounts: dict[
        str, np.ndarray
    ]  # per agent, (4, 4) camera (optical: z fwd, x right, y down) → base_link

    @property
    def agents(self) -> list[str]:
        seen = {a for f in self.frames for a in f.agents}
        return sorted(seen, key=schema.agent_sort_key)


@dataclass
class Stamped:
    """One message of a stream: source log time and decoded payload."""

    t_ns: int
    value: Any


@dataclass
class Recording:
    """Unsynchronised streams as a source read them (before `sync`)."""

    info: TrialInfo
    path: str  # where it was read from, for error messages and quarantine entries
    images: dict[str, list[Stamped]] = field(default_factory=dict)  # agent → JPEG bytes
    lidar: dict[str, list[Stamped]] = field(default_factory=dict)  # agent → (N, 4) float32
    depth: dict[str, list[Stamped]] = field(
        default_factory=dict
    )  # agent → (H, W) uint16 mm (optional)
    poses: dict[str, list[Stamped]] = field(
        default_factory=dict
    )  # agent → (4, 4) base_link → world
    speeds: dict[str, list[Stamped]] = field(default_factory=dict)  # agent → m/s (optional)
    actions: list[Stamped] = field(default_factory=list)  # ego action dicts
    hazard: list[Stamped] = field(default_factory=list)  # hazard visibility dicts (optional)
    actors: list[Stamped] = field(default_factory=list)  # ground-truth actor boxes (optional)
    cameras: dict[str, CameraIntrinsics] = field(default_factory=dict)
    lidar_mounts: dict[str, np.ndarray] = field(default_factory=dict)
    camera_mounts: dict[str, np.ndarray] = field(default_factory=dict)
    # what the adapter did or found without refusing the recording, kind → one line (e.g.
    # "quaternions_normalised"): ingest lists each in the quarantine as a note, the card counts them
    notes: dict[str, str] = field(default_factory=dict)

    @property
    def agents(self) -> list[str]:
        names = set(self.images) | set(self.lidar) | set(self.poses)
        return sorted(names, key=schema.agent_sort_key)
