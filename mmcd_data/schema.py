"""Every name of the data contract (DESIGN §2–4), held once.

Topics, metadata records, WebDataset member names, manifest columns, dataset paths and the
case masks are defined here and imported everywhere else, so a rename is a one-line change.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

# --- Agents (DESIGN §2) ------------------------------------------------------------------------
EGO = "ego"
MAX_GROUND_COLLABORATORS = 4
GROUND_COLLABORATORS = tuple(f"cav{i}" for i in range(1, MAX_GROUND_COLLABORATORS + 1))
AERIAL_COLLABORATORS = ("uav1", "uav2")
AGENT_RE = re.compile(r"^(ego|cav[1-9]|uav[1-9])$")
MAX_AGENTS = 5  # ego + 4 collaborators: the paper's "up to four connected vehicles"


def is_agent(name: str) -> bool:
    return bool(AGENT_RE.match(name))


def agent_sort_key(name: str) -> tuple[int, str]:
    """Ego first, then ground, then aerial collaborators, each in numeric order."""
    kind = 0 if name == EGO else 1 if name.startswith("cav") else 2
    return kind, f"{name[3:]:>4}"


# --- Units and defaults (DESIGN §2, paper §IV-A) -----------------------------------------------
DEFAULT_RATE_HZ = 10.0
DEFAULT_COMM_RANGE_M = 150.0
DEFAULT_BRAKE_THRESHOLD = 0.5  # continuous brake ≥ threshold → label 1

# --- Trial recording, MCAP profile (DESIGN §3) -------------------------------------------------
TOPIC_CAMERA = "/{agent}/camera/front"
TOPIC_CALIBRATION = "/{agent}/camera/front/calibration"
TOPIC_LIDAR = "/{agent}/lidar"
TOPIC_TF = "/tf"
TOPIC_ACTION = "/ego/action"
# Per-agent kinematic state that FrameTransforms cannot carry: JSON {"speed": m/s}.
TOPIC_STATE = "/{agent}/state"
# Ground truth the generator knows from hit geometry IDs: per agent, LiDAR returns and camera
# pixels on the hazard actor (the one that makes the ego brake). Sources without it omit it.
TOPIC_HAZARD = "/ground_truth/hazard_visibility"

FRAME_WORLD = "world"
FRAME_BASE = "{agent}/base_link"
FRAME_LIDAR = "{agent}/lidar"
FRAME_CAMERA = "{agent}/camera_front"

METADATA_TRIAL = "mmcd.trial"
TRIAL_METADATA_KEYS = ("scenario", "trial_id", "seed", "source", "origin", "rate_hz", "comm_range_m")
MCAP_CHUNK_SIZE = 1024 * 1024  # zstd chunks ≤ 1 MiB
MCAP_PROFILE = ""  # Foxglove protobuf profile: empty string per the MCAP spec

TRIAL_ID_RE = re.compile(r"^[A-Za-z0-9_-]+$")  # no dots: the id is part of a WebDataset key
ACTION_KEYS = ("brake", "throttle", "steer", "speed")


def trial_id(scenario: str, index: int) -> str:
    return f"{scenario}-{index:04d}"


def topic(template: str, agent: str) -> str:
    return template.format(agent=agent)


# --- Scenarios (DESIGN §5) ---------------------------------------------------------------------
GROUND_SCENARIOS = ("overtaking", "left_turn", "red_light")
AERIAL_SCENARIOS = tuple(f"aerial_{s}" for s in GROUND_SCENARIOS)
SCENARIOS = GROUND_SCENARIOS + AERIAL_SCENARIOS

# --- WebDataset sample (DESIGN §4) -------------------------------------------------------------
KEY_TEMPLATE = "{trial_id}_{frame:06d}"
MEMBER_RGB = "{agent}.rgb.jpg"
MEMBER_LIDAR = "{agent}.lidar.npy"
MEMBER_META = "meta.json"
MEMBER_BRAKE = "brake.cls"
# meta.json: the ground-truth box of the actor that makes the ego brake, world frame, present
# only when there is one: {"id", "class", "center": [x, y, z], "size": [l, w, h], "yaw", "velocity"}
META_HAZARD_ACTOR = "hazard_actor"
RGB_SUFFIX = ".rgb.jpg"
LIDAR_SUFFIX = ".lidar.npy"
LIDAR_DTYPE = np.dtype("<f4")
LIDAR_COLUMNS = ("x", "y", "z", "intensity")
SHARD_MTIME = 0  # fixed tar mtime: shards are byte-reproducible

MODALITY_RGB = "rgb"
MODALITY_LIDAR = "lidar"
MODALITIES = (MODALITY_RGB, MODALITY_LIDAR)
MEMBER_BY_MODALITY = {MODALITY_RGB: MEMBER_RGB, MODALITY_LIDAR: MEMBER_LIDAR}


def sample_key(trial: str, frame: int) -> str:
    return KEY_TEMPLATE.format(trial_id=trial, frame=frame)


def member(template: str, agent: str) -> str:
    return template.format(agent=agent)


def parse_member(name: str) -> tuple[str | None, str]:
    """'cav1.lidar.npy' → ('cav1', 'lidar.npy'); 'meta.json' → (None, 'meta.json')."""
    head, _, rest = name.partition(".")
    if is_agent(head):
        return head, rest
    return None, name


# --- Dataset on disk (DESIGN §4) ---------------------------------------------------------------
DATASET_CARD = "README.md"
MANIFEST = "manifest.parquet"
TRIALS_DIR = "trials"
TRIAL_FILE = "{trial_id}.mcap"
SHARDS_DIR = "shards"
SHARD_TEMPLATE = "{scenario}-{index:05d}.tar"
QUARANTINE = "quarantine.jsonl"
CASES_DIR = "cases"
SPLITS = ("train", "test")
RESOLVED_CONFIG = "config.json"  # the resolved config saved next to every output

# One row per sample. `agents` and `modalities` are sorted lists of strings ("ego", "rgb"...),
# `sizes` maps member name → bytes, `sha256` is the shard's digest for that row's shard.
MANIFEST_COLUMNS = (
    "key", "trial_id", "scenario", "frame", "t_ns", "brake", "agents", "modalities",
    "shard", "offset", "sizes", "sha256",
)


# --- Cases (paper §IV-A, DESIGN §4) ------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    name: str
    train: frozenset[str]
    test: frozenset[str]
    solo: bool = False

    @property
    def folder(self) -> str:
        return f"{self.name}-solo" if self.solo else self.name

    def modalities(self, split: str) -> frozenset[str]:
        return self.train if split == "train" else self.test


_RGB, _LIDAR = frozenset({MODALITY_RGB}), frozenset({MODALITY_LIDAR})
_BOTH = _RGB | _LIDAR
CASE_MODALITIES = {"A": (_RGB, _RGB), "B": (_LIDAR, _LIDAR), "C": (_BOTH, _BOTH), "D": (_BOTH, _RGB)}


def case(name: str, solo: bool = False) -> Case:
    """'D' or 'D-solo' → the Case; raises ValueError naming the valid ones."""
    if name.endswith("-solo"):
        name, solo = name[: -len("-solo")], True
    if name not in CASE_MODALITIES:
        raise ValueError(f"unknown case {name!r}; expected one of {', '.join(CASE_MODALITIES)}")
    train, test = CASE_MODALITIES[name]
    return Case(name, train, test, solo)


ALL_CASES = tuple(case(n, solo) for solo in (False, True) for n in CASE_MODALITIES)
