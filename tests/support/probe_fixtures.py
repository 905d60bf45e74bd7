"""A small synthetic dataset whose brake label is carried by known inputs, for the probe tests.

Per frame the ego drives along x; a hazard actor (in meta.json's ground truth) sits close ahead
and closing in brake frames, far away (or absent) in the others. Every agent's LiDAR holds the
same amount of above-ground clutter, uniform over the probe grid; only in brake frames, and only
in the collaborator's scan, a cluster of returns sits on the hazard. Each agent has its own
random pose and a non-trivial LiDAR mount, so the cluster lands in one ego-frame cell only when
points are moved into the ego frame correctly. Samples are written with the real writers
(samples, shards, manifest, card); `split.run` makes the case folders.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mmcd_data import schema
from mmcd_data.dataset import card, manifest, samples, shards
from support.synthetic_trial import make_jpeg, make_pose

HAZARD_EGO_XY = (30.0, 10.0)  # where the hazard is in the ego frame in brake frames (metres)
CLUTTER, CLUSTER = (
    400,
    60,
)  # points per scan; of the collaborator's, CLUSTER sit on the hazard in brake frames
MOUNT = make_pose(0.5, 0.0, 1.8, 0.1)  # LiDAR → base_link: shifted, raised and turned a little


def world_from_ego(ego_pose: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return xyz @ ego_pose[:3, :3].T + ego_pose[:3, 3]


def to_lidar(pose: np.ndarray, world: np.ndarray) -> np.ndarray:
    """World points → the agent's LiDAR frame (the inverse of what the probe applies)."""
    t = np.linalg.inv(pose @ MOUNT)
    return world @ t[:3, :3].T + t[:3, 3]


def scan(
    rng: np.random.Generator, ego_pose: np.ndarray, pose: np.ndarray, cluster: bool
) -> np.ndarray:
    ego_xyz = np.column_stack(
        [
            rng.uniform(-20, 80, CLUTTER),
            rng.uniform(-50, 50, CLUTTER),
            rng.uniform(0.8, 3.0, CLUTTER),
        ]
    )
    if cluster:
        ego_xyz[:CLUSTER] = [*HAZARD_EGO_XY, 1.2] + rng.uniform(-0.8, 0.8, (CLUSTER, 3)) * [
            1,
            1,
            0.5,
        ]
    pts = to_lidar(pose, world_from_ego(ego_pose, ego_xyz))
    return np.column_stack([pts, rng.uniform(0, 1, len(pts))]).astype(np.float32)


def frame_sample(
    rng: np.random.Generator,
    scenario: str,
    trial: str,
    index: int,
    brake: bool,
    hazard_truth: bool = True,
) -> dict:
    ego_pose = make_pose(
        2.0 * index + rng.uniform(-5, 5), rng.uniform(-3, 3), 0.0, rng.uniform(-0.3, 0.3)
    )
    cav_pose = make_pose(
        rng.uniform(-40, 40), rng.uniform(-40, 40), 0.0, rng.uniform(-np.pi, np.pi)
    )
    ego_speed = float(rng.uniform(4, 8))
    meta = {
        "scenario": scenario,
        "trial_id": trial,
        "frame": index,
        "t_ns": index * 100_000_000,
        "brake": int(brake),
        "brake_raw": float(brake),
        "action": {"speed": ego_speed},
        "agents": {
            a: {
                "pose": p,
                "speed": ego_speed if a == schema.EGO else 3.0,
                "lidar_mount": MOUNT,
                "modalities": list(schema.MODALITIES),
            }
            for a, p in ((schema.EGO, ego_pose), ("cav1", cav_pose))
        },
    }
    if hazard_truth and (
        brake or rng.uniform() < 0.7
    ):  # drive frames: the hazard far off to the side, or no hazard at all
        rel = [*HAZARD_EGO_XY, 0.8] if brake else [rng.uniform(60, 80), rng.uniform(-45, -30), 0.8]
        velocity = (
            ego_pose[:3, :3] @ np.array([-8.0, 0.0, 0.0]) if brake else np.array([0.0, 5.0, 0.0])
        )
        meta[schema.META_HAZARD_ACTOR] = {
            "id": 7,
            "class": "car",
            "center": world_from_ego(ego_pose, np.array(rel)),
            "size": [4.5, 1.9, 1.5],
            "yaw": 0.0,
            "velocity": velocity,
        }
    sample = {
        "__key__": schema.sample_key(trial, index),
        schema.MEMBER_META: samples.encode_json(meta),
        schema.MEMBER_BRAKE: b"1" if brake else b"0",
    }
    for k, (agent, pose) in enumerate(((schema.EGO, ego_pose), ("cav1", cav_pose))):
        sample[schema.member(schema.MEMBER_LIDAR, agent)] = samples.encode_npy(
            scan(rng, ego_pose, pose, brake and agent != schema.EGO)
        )
        sample[schema.member(schema.MEMBER_RGB, agent)] = make_jpeg(int(rng.integers(1 << 30)) + k)
    return sample


def build_probe_dataset(
    root: Path,
    scenarios=("left_turn", "overtaking"),
    trials: int = 4,
    frames: int = 30,
    seed: int = 0,
    hazard_truth: bool = True,
) -> list[dict]:
    """Every trial brakes on about a third of its frames; `hazard_truth=False` leaves the hazard
    actor out of meta.json (a source without ground truth). Returns the manifest rows."""
    rng = np.random.default_rng(seed)
    rows = []
    for scenario in scenarios:
        stream = [
            frame_sample(
                rng,
                scenario,
                schema.trial_id(scenario, t),
                i,
                bool(rng.uniform() < 0.35),
                hazard_truth,
            )
            for t in range(trials)
            for i in range(frames)
        ]
        facts = {s["__key__"]: manifest.sample_row(s) for s in stream}
        for info in shards.write_shards(stream, root / schema.SHARDS_DIR, scenario, 20):
            rows += [
                {
                    **facts[e.key],
                    "shard": f"{schema.SHARDS_DIR}/{info.name}",
                    "offset": e.offset,
                    "sizes": dict(e.sizes),
                    "sha256": info.sha256,
                }
                for e in info.samples
            ]
    manifest.write_manifest(rows, root / schema.MANIFEST)
    card.write_card(
        root, rows, title="probe fixture", creation={"source": "tests/support/probe_fixtures.py"}
    )
    return rows
