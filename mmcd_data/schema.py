"""Every name of the data contract (docs/data-contract.md §1, §2, §3, §4), held once.

Topics, metadata records, WebDataset member names, manifest columns, dataset paths and the
case masks are defined here and imported everywhere else, so a rename is a one-line change.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from mmcd_data.errors import UserError

# --- Agents (docs/data-contract.md §1) ------------------------------------------------------------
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


# --- Units and defaults (docs/data-contract.md §1, paper §IV-A) -----------------------------------
DEFAULT_RATE_HZ = 10.0
DEFAULT_COMM_RANGE_M = 150.0
DEFAULT_BRAKE_THRESHOLD = 0.5  # continuous brake ≥ threshold → label 1

# --- Trial recording, MCAP profile (docs/data-contract.md §2) -------------------------------------
TOPIC_CAMERA = "/{agent}/camera/front"
TOPIC_CALIBRATION = "/{agent}/camera/front/calibration"
# Optional (`mmcd-data generate --depth`, or a ROS 2 depth camera): the front camera's depth image,
# registered to it (same mount and intrinsics), as a foxglove.RawImage of DEPTH_ENCODING.
TOPIC_DEPTH = "/{agent}/camera/front/depth"
DEPTH_ENCODING = "16UC1"  # ROS REP 118: uint16 millimetres of optical-axis depth, 0 = no return
DEPTH_DTYPE = np.dtype("<u2")
DEPTH_MM_PER_M = 1000.0
TOPIC_LIDAR = "/{agent}/lidar"
TOPIC_TF = "/tf"
TOPIC_ACTION = "/ego/action"
# Per-agent kinematic state that FrameTransforms cannot carry: JSON {"speed": m/s}.
TOPIC_STATE = "/{agent}/state"
# Ground truth the generator knows from hit geometry IDs: per agent, LiDAR returns and camera
# pixels on the hazard actor (the one that makes the ego brake). Sources without it omit it.
TOPIC_HAZARD = "/ground_truth/hazard_visibility"
# Ground-truth boxes the generator knows: JSON per frame {"hazard": actor id or null, "actors":
# [{"id", "class", "center": [x, y, z], "size": [l, w, h], "yaw", "velocity": [vx, vy, vz]}]} in
# the world frame (centre of the box, yaw about +z). Sources without it omit it.
TOPIC_ACTORS = "/ground_truth/actors"
# The same boxes as a foxglove.SceneUpdate, for Foxglove's 3D panel (hazard red); derived, so
# readers skip it.
TOPIC_SCENE = "/ground_truth/scene"
ACTOR_CLASSES = ("car", "van", "truck", "uav")

FRAME_WORLD = "world"
FRAME_BASE = "{agent}/base_link"
FRAME_LIDAR = "{agent}/lidar"
FRAME_CAMERA = "{agent}/camera_front"

METADATA_TRIAL = "mmcd.trial"
TRIAL_METADATA_KEYS = (
    "scenario",
    "trial_id",
    "seed",
    "source",
    "origin",
    "rate_hz",
    "comm_range_m",
)
MCAP_CHUNK_SIZE = 1024 * 1024  # zstd chunks ≤ 1 MiB
MCAP_PROFILE = ""  # Foxglove protobuf profile: empty string per the MCAP spec

TRIAL_ID_RE = re.compile(r"^[A-Za-z0-9_-]+$")  # no dots: the id is part of a WebDataset key
ACTION_KEYS = ("brake", "throttle", "steer", "speed")


def trial_id(scenario: str, index: int) -> str:
    return f"{scenario}-{index:04d}"


def topic(template: str, agent: str) -> str:
    return template.format(agent=agent)


# --- Scenarios (docs/generator.md §1) -------------------------------------------------------------
GROUND_SCENARIOS = ("overtaking", "left_turn", "red_light")
AERIAL_SCENARIOS = tuple(f"aerial_{s}" for s in GROUND_SCENARIOS)
SCENARIOS = GROUND_SCENARIOS + AERIAL_SCENARIOS


def scenario_sort_key(scenario: str) -> tuple[int, str]:
    """Built-in scenarios in their declared order, then any other (a source's own) by name."""
    return (SCENARIOS.index(scenario) if scenario in SCENARIOS else len(SCENARIOS), scenario)


# --- WebDataset sample (docs/data-contract.md §3.2) -----------------------------------------------
KEY_TEMPLATE = "{trial_id}_{frame:06d}"
MEMBER_RGB = "{agent}.rgb.jpg"
MEMBER_LIDAR = "{agent}.lidar.npy"
# (H, W) uint16 little-endian depth in mm, registered to `{agent}.rgb.jpg`; present only where the
# source records depth. A channel of the RGB-D front camera: masks, the manifest's `modalities`
# and the loaders count it as the camera modality (`_MODALITY_BY_REST`).
MEMBER_DEPTH = "{agent}.depth.npy"
MEMBER_META = "meta.json"
MEMBER_BRAKE = "brake.cls"
# meta.json: the ground-truth box of the actor that makes the ego brake, world frame, present
# only when there is one: {"id", "class", "center": [x, y, z], "size": [l, w, h], "yaw", "velocity"}
META_HAZARD_ACTOR = "hazard_actor"
# meta.json: every vehicle of `/ground_truth/actors` within ACTOR_RANGE_M of the ego, world frame,
# each with how many of each agent's LiDAR returns fall inside its box (an occlusion-aware "who
# sees it"), present only when the source has the actors' ground truth: [{"id", "class",
# "center", "size", "yaw", "velocity", "lidar_returns": {agent: n}}]
META_ACTORS = "actors"
META_LIDAR_RETURNS = "lidar_returns"
# Farther from the ego, a car is under a pixel of the model's input in every camera near the ego
# and outside every ego-frame grid the toolkit draws (the LiDAR stage's box ends at 60 m).
ACTOR_RANGE_M = 100.0
# The other keys of meta.json (docs/data-contract.md §3.2; written by `samples.frame_meta`, read
# through `sample_meta`): per frame ...
META_SCENARIO = "scenario"
META_TRIAL_ID = "trial_id"
META_FRAME = "frame"
META_T_NS = "t_ns"
META_BRAKE = "brake"
META_BRAKE_RAW = "brake_raw"
META_ACTION = "action"
META_AGENTS = "agents"  # {agent: {the META_AGENT_* keys}}
# {"actor": id or null, "agents": {agent: {"pixels", "lidar_returns"}}}: the hazard's hit counts,
# where the source has them
META_HAZARD = "hazard"
# ... and per agent
META_POSE = "pose"  # 4×4 base_link → world
META_SPEED = "speed"  # m/s
META_DISTANCE = "distance_m"  # to the ego
META_LIDAR_MOUNT = "lidar_mount"  # 4×4 LiDAR → base_link
META_CAMERA_MOUNT = "camera_mount"  # 4×4 camera → base_link
META_CAMERA = "camera"  # intrinsics {"width", "height", "fx", "fy", "cx", "cy"}
META_MODALITIES = "modalities"
RGB_SUFFIX = ".rgb.jpg"
LIDAR_SUFFIX = ".lidar.npy"
DEPTH_SUFFIX = ".depth.npy"
LIDAR_DTYPE = np.dtype("<f4")
LIDAR_COLUMNS = ("x", "y", "z", "intensity")
SHARD_MTIME = 0  # fixed tar mtime: shards are byte-reproducible

MODALITY_RGB = "rgb"
MODALITY_LIDAR = "lidar"
MODALITIES = (MODALITY_RGB, MODALITY_LIDAR)
MEMBER_BY_MODALITY = {MODALITY_RGB: MEMBER_RGB, MODALITY_LIDAR: MEMBER_LIDAR}

# --- Training targets derived from the recording (docs/data-contract.md §4.3) -------------------
# Written by `mmcd-data split` into the train split of a case that trains an RGB model, from the
# sample's own LiDAR, mounts and poses (mmcd_data.dataset.lidar_targets): every recording with a
# camera and a LiDAR has them, simulator or not. Not a sensor: no model input, never in a test
# split.
MODALITY_TARGET = "target"
# (TARGET_DEPTH_SHAPE) uint16 mm, as MEMBER_DEPTH: the agent's LiDAR returns projected into its
# front camera, the nearest per cell of a grid over the whole image, 0 = no return there.
MEMBER_TARGET_DEPTH = "{agent}.target_depth.npy"
TARGET_DEPTH_SUFFIX = ".target_depth.npy"
TARGET_DEPTH_SHAPE = (48, 64)  # rows × columns over the image, in normalised image coordinates
# (3, X, Y) uint8, counts clipped at 255: per cell of OCCUPANCY_GRID in the ego's ground frame
# (base_link: x forward, y left), the LiDAR returns of every agent the case keeps by their height
# above that agent's own ground (OCCUPANCY_BANDS_M): on it (0, the road: seen and free), at a
# vehicle's height (1) and above one (2: walls, trees, poles: what stands still).
MEMBER_TARGET_OCCUPANCY = "target_occupancy.npy"
# The LiDAR stage's box of the cpu preset (5 m behind to 60 m ahead, ±20 m), 2.5 m cells.
OCCUPANCY_GRID = {"x": (-5.0, 60.0), "y": (-20.0, 20.0), "cell_m": 2.5}
OCCUPANCY_SHAPE = (3, 26, 16)
OCCUPANCY_BANDS_M = (0.3, 2.5, 8.0)  # the edges between the channels' height bands, and the top
OCCUPANCY_DTYPE = np.dtype("u1")


def sample_key(trial: str, frame: int) -> str:
    return KEY_TEMPLATE.format(trial_id=trial, frame=frame)


# KEY_TEMPLATE over TRIAL_ID_RE: the trial id may hold "_", so the frame is the last "_" field
SAMPLE_KEY_RE = re.compile(r"^([A-Za-z0-9_-]+)_([0-9]{6})$")


def parse_sample_key(key: str) -> tuple[str, int]:
    """The inverse of `sample_key`: 'overtaking-0003_000012' → ('overtaking-0003', 12). A key not
    of KEY_TEMPLATE is a ValueError: the shard reader refuses such names before any caller sees
    one."""
    m = SAMPLE_KEY_RE.match(key)
    if m is None:
        raise ValueError(f"sample key {key!r} is not '{{trial_id}}_{{frame:06d}}'")
    return m.group(1), int(m.group(2))


def member(template: str, agent: str) -> str:
    return template.format(agent=agent)


def parse_member(name: str) -> tuple[str | None, str]:
    """'cav1.lidar.npy' → ('cav1', 'lidar.npy'); 'meta.json' → (None, 'meta.json')."""
    head, _, rest = name.partition(".")
    if is_agent(head):
        return head, rest
    return None, name


PLAIN_MEMBERS = (MEMBER_META, MEMBER_BRAKE)  # members of every sample, not of one agent
_MODALITY_BY_REST = {template.partition(".")[2]: m for m, template in MEMBER_BY_MODALITY.items()}
_MODALITY_BY_REST[MEMBER_DEPTH.partition(".")[2]] = MODALITY_RGB  # the depth channel of the camera
_MODALITY_BY_REST[MEMBER_TARGET_DEPTH.partition(".")[2]] = MODALITY_TARGET
# The .npy members whose layout is fixed: suffix → (dtype, shape; an int = only the rank).
NPY_LAYOUTS = {
    DEPTH_SUFFIX: (DEPTH_DTYPE, 2),
    TARGET_DEPTH_SUFFIX: (DEPTH_DTYPE, TARGET_DEPTH_SHAPE),
    MEMBER_TARGET_OCCUPANCY: (OCCUPANCY_DTYPE, OCCUPANCY_SHAPE),
}


def npy_layout(name: str) -> tuple[np.dtype, tuple[int, ...] | int] | None:
    """The fixed layout of an .npy member (by its name's end), None for one without (LiDAR)."""
    return next((v for k, v in NPY_LAYOUTS.items() if name.endswith(k)), None)


def member_modality_problem(name: str) -> tuple[str | None, str | None, str | None]:
    """The one parser of a sample member name (the part after the key):
    'cav1.lidar.npy' → ('cav1', 'lidar', None); 'meta.json' → (None, None, None); a training
    target → (agent or None, MODALITY_TARGET, None); a name outside the data contract →
    (None, None, why). Callers that raise, report or filter all use this."""
    agent, rest = parse_member(name)
    if agent is None:
        if name in PLAIN_MEMBERS:
            return None, None, None
        if name == MEMBER_TARGET_OCCUPANCY:
            return None, MODALITY_TARGET, None
        return None, None, f"unexpected sample member {name!r}"
    modality = _MODALITY_BY_REST.get(rest)
    if modality is None:
        return None, None, f"unexpected sample member {name!r}"
    return agent, modality, None


def member_modality(name: str) -> tuple[str | None, str | None]:
    """'cav1.lidar.npy' → ('cav1', 'lidar'); 'meta.json' → (None, None); ValueError for a member
    that is neither a sensor member nor meta.json / brake.cls, so an unexpected member is reported
    rather than copied or dropped unseen."""
    agent, modality, problem = member_modality_problem(name)
    if problem:
        raise ValueError(problem)
    return agent, modality


# --- Dataset on disk (docs/data-contract.md §3.1) -------------------------------------------------
DATASET_CARD = "README.md"
MANIFEST = "manifest.parquet"
TRIALS_DIR = "trials"
TRIAL_FILE = "{trial_id}.mcap"
SHARDS_DIR = "shards"
SHARD_TEMPLATE = "{scenario}-{index:05d}.tar"
QUARANTINE = "quarantine.jsonl"
# The tails of a quarantine note's kind for an optional stream (`{agent}_depth_left_out`,
# `objects_left_out`, `semantic_lidar_ignored`, `{agent}_depth_registered`): the dataset card says
# which trials have depth and ground-truth objects where any such note, or any depth, is there.
NOTE_LEFT_OUT, NOTE_IGNORED, NOTE_REGISTERED = "left_out", "ignored", "registered"
OPTIONAL_NOTE_TAILS = (NOTE_LEFT_OUT, NOTE_IGNORED, NOTE_REGISTERED)
CASES_DIR = "cases"
SPLITS = ("train", "test")
RESOLVED_CONFIG = "config.json"  # the resolved config saved next to every output

# One row per sample. `agents` and `modalities` are sorted lists of strings ("ego", "rgb"...),
# `sizes` maps member name → bytes, `sha256` is the shard's digest for that row's shard.
MANIFEST_COLUMNS = (
    "key",
    "trial_id",
    "scenario",
    "frame",
    "t_ns",
    "brake",
    "agents",
    "modalities",
    "shard",
    "offset",
    "sizes",
    "sha256",
)


# --- Cases (paper §IV-A, docs/data-contract.md §4.1) ----------------------------------------------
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
CASE_MODALITIES = {
    "A": (_RGB, _RGB),
    "B": (_LIDAR, _LIDAR),
    "C": (_BOTH, _BOTH),
    "D": (_BOTH, _RGB),
}


def case(name: str, solo: bool = False) -> Case:
    """'D' or 'D-solo' → the Case; a UserError naming the valid ones."""
    if name.endswith("-solo"):
        name, solo = name[: -len("-solo")], True
    if name not in CASE_MODALITIES:
        raise UserError(f"unknown case {name!r}; expected one of {', '.join(CASE_MODALITIES)}")
    train, test = CASE_MODALITIES[name]
    return Case(name, train, test, solo)


ALL_CASES = tuple(case(n, solo) for solo in (False, True) for n in CASE_MODALITIES)
