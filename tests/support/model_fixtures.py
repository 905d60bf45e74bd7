"""Tiny case folders for the trainer's tests, written directly as tar shards with the member names
of mmcd_data/schema.py, so the loader and trainer tests do not depend on the curation pipeline.

The label is visible in both modalities (a brake frame has a red image and a LiDAR cluster close
ahead), so a small model can learn it in a few steps.
"""

from __future__ import annotations

import io
import json
import tarfile
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from mmcd_data import schema
from mmcd_data.dataset.samples import encode_array
from mmcd_data.split import cases
from support.synthetic_trial import make_jpeg

TINY_MODEL = {  # sizes small enough for CPU tests in seconds
    "image_size": 32,
    "rgb_trunk": "small",  # a real, narrower ResNet: a tiny model needs no 11 M-parameter trunk
    "rgb_feature_dim": 32,
    "attention_heads": 2,
    "aggregator_dim": 32,
    "lidar_points": 64,
    "keypoints": [32, 16],
    "lidar_feature_dim": 32,
    "mlp_hidden": 32,
}


def tiny_preset(
    path: Path,
    epochs: int = 2,
    batch_size: int = 4,
    workers: int = 0,
    model: dict | None = None,
    **train,
) -> Path:
    lines = [
        "[train]",
        f"epochs = {epochs}",
        f"batch_size = {batch_size}",
        "lr = 1e-3",
        f"workers = {workers}",
        "frame_stride = 1",
    ]
    lines += [f"{k} = {json.dumps(v)}" for k, v in train.items()]
    lines += ["", "[kd]", "temperature = 3.0", "alpha = 0.5", "", "[model]"]
    lines += [f"{k} = {json.dumps(v)}" for k, v in (TINY_MODEL | (model or {})).items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def points(brake: int, seed: int, n: int = 80) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centre = np.array([4.0, 0.0, 0.0]) if brake else np.array([40.0, 10.0, 0.0])
    xyz = centre + rng.normal(0, 1.0, (n, 3))
    return np.concatenate([xyz, rng.uniform(0, 1, (n, 1))], axis=1).astype(np.float32)


def pose(x: float, y: float = 0.0, yaw: float = 0.0) -> list[list[float]]:
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:2, 3] = (x, y)
    return m.tolist()


def lidar_mount(z: float = 1.8) -> list[list[float]]:
    m = np.eye(4)
    m[2, 3] = z
    return m.tolist()


CAMERA = {"width": 40, "height": 30, "fx": 20.0, "fy": 20.0, "cx": 20.0, "cy": 15.0}
# base_link → camera (optical: z forward, x right, y down), 1.5 m up at the front of the roof
CAMERA_MOUNT = [
    [0.0, 0.0, 1.0, 1.0],
    [-1.0, 0.0, 0.0, 0.0],
    [0.0, -1.0, 0.0, 1.5],
    [0.0, 0.0, 0.0, 1.0],
]


def hazard_ground_truth(
    agent_poses: dict[str, list], brake: int, visible_to, lateral: float = 0.0
) -> dict:
    """meta.json's hazard records: a car 20 m ahead of the first agent in `visible_to` (and
    `lateral` m to its left), seen by those agents (100 px) on brake frames, by nobody
    otherwise."""
    witness = next(
        (a for a in agent_poses if visible_to is None or a in visible_to), next(iter(agent_poses))
    )
    centre = (np.asarray(agent_poses[witness]) @ np.array([20.0, lateral, 0.75, 1.0]))[:3]
    box = {
        "id": 7,
        "class": "car",
        "center": centre.tolist(),
        "size": [4.0, 1.8, 1.5],
        "yaw": 0.0,
        "velocity": [-8.0, 0.0, 0.0],
    }
    pixels = {
        a: {
            "pixels": 100 if brake and (visible_to is None or a in visible_to) else 0,
            "lidar_returns": 0,
        }
        for a in agent_poses
    }
    # every vehicle's records: here the hazard alone, with its LiDAR returns as its pixels
    returns = {a: 50 if c["pixels"] else 0 for a, c in pixels.items()}
    actors = [{**box, schema.META_LIDAR_RETURNS: returns}]
    return {
        schema.META_HAZARD_ACTOR: box,
        "hazard": {"actor": 7, "agents": pixels},
        schema.META_ACTORS: actors,
    }


def sample(
    trial: str,
    scenario: str,
    frame: int,
    agents: tuple[str, ...],
    case: schema.Case,
    split: str,
    corrupt_lidar: bool = False,
    visible_to: tuple[str, ...] | None = None,
    ground_truth: bool = False,
    lidar_targets: bool = False,
) -> dict[str, bytes]:
    """One sample; the label shows in the data of the agents in `visible_to` (default: all), the
    others always look like a drive frame. `ground_truth` adds cameras and the hazard records
    the auxiliary targets come from (mmcd_data.dataset.view_targets); `lidar_targets` adds cameras
    and, in a split an RGB model trains on, the targets `mmcd-data split` derives from the LiDAR
    (mmcd_data.dataset.lidar_targets), from every agent's cloud whether the case keeps it or not."""
    brake = int(frame % 3 == 0)
    key = schema.sample_key(trial, frame)
    mods = case.modalities(split)
    kept = agents if not case.solo else (schema.EGO,)
    out: dict[str, bytes] = {}
    meta_agents = {}
    for k, agent in enumerate(kept):
        seed = zlib.crc32(f"{trial}/{frame}/{agent}".encode())
        shown = brake if visible_to is None or agent in visible_to else 0
        if schema.MODALITY_RGB in mods:
            out[schema.member(schema.MEMBER_RGB, agent)] = make_jpeg(seed, 40, 30, brake=shown)
        if schema.MODALITY_LIDAR in mods:
            data = encode_array(points(shown, seed))
            out[schema.member(schema.MEMBER_LIDAR, agent)] = (
                b"\x00garbage" if corrupt_lidar else data
            )
        meta_agents[agent] = {
            "pose": pose(10.0 * k + 0.5 * frame, 2.0 * k, 0.1 * k),
            "lidar_mount": lidar_mount(),
            "speed": 5.0,
            "distance_m": 10.0 * k,
        }
        if ground_truth or lidar_targets:
            meta_agents[agent] |= {"camera": CAMERA, "camera_mount": CAMERA_MOUNT}
    meta = {
        "scenario": scenario,
        "trial_id": trial,
        "frame": frame,
        "t_ns": frame * 100_000_000,
        "brake_raw": float(brake),
        "agents": meta_agents,
    }
    if ground_truth:
        meta |= hazard_ground_truth(
            {a: e["pose"] for a, e in meta_agents.items()}, brake, visible_to
        )
    if lidar_targets and cases.trains_rgb(case, split):
        clouds = {
            schema.member(schema.MEMBER_LIDAR, a): encode_array(points(
                brake if visible_to is None or a in visible_to else 0,
                zlib.crc32(f"{trial}/{frame}/{a}".encode()),
            ))
            for a in kept
        }  # fmt: skip
        full = {"__key__": key, **out, **clouds}
        out |= cases.derived_targets(full, meta, case)
    out[schema.MEMBER_META] = json.dumps(meta, sort_keys=True).encode()
    out[schema.MEMBER_BRAKE] = str(brake).encode()
    return {f"{key}.{name}": data for name, data in sorted(out.items())}


def write_tar(path: Path, members: dict[str, bytes]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with tarfile.open(path, "w", format=tarfile.USTAR_FORMAT) as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            info.mtime = schema.SHARD_MTIME
            tar.addfile(info, io.BytesIO(data))


def write_case(
    root: Path,
    name: str = "C",
    scenarios: tuple[str, ...] = ("overtaking", "left_turn"),
    trials: int = 2,
    frames: int = 6,
    agents: tuple[str, ...] = ("ego", "cav1", "cav2"),
    per_shard: int = 3,
    corrupt_lidar: bool = False,
    config: bool = True,
    visible_to: tuple[str, ...] | None = None,
    ground_truth: bool = False,
    lidar_targets: bool = False,
) -> Path:
    """cases/<name>/{train,test}/*.tar (+ config.json naming the case); returns the case folder.
    `name` may end in -solo (ego members only)."""
    case = schema.case(name.removesuffix("-solo"), solo=name.endswith("-solo"))
    folder = root / "cases" / case.folder
    for split in schema.SPLITS:
        members: list[dict[str, bytes]] = []
        for scenario in scenarios:
            for t in range(trials):
                index = t if split == "train" else t + trials
                trial = schema.trial_id(scenario, index)
                members += [
                    sample(
                        trial,
                        scenario,
                        f,
                        agents,
                        case,
                        split,
                        corrupt_lidar,
                        visible_to,
                        ground_truth,
                        lidar_targets,
                    )
                    for f in range(frames)
                ]
        for i in range(0, len(members), per_shard):
            shard = {k: v for m in members[i : i + per_shard] for k, v in m.items()}
            write_tar(folder / split / f"part-{i // per_shard:05d}.tar", shard)
    if config:
        (folder / schema.RESOLVED_CONFIG).write_text(
            json.dumps({"case": case.name, "solo": case.solo})
        )
    return folder


def interrupted_then_resumed(run: Callable[[bool], dict], monkeypatch, at_epoch: int = 1) -> dict:
    """`run(resume=False)` stopped by a KeyboardInterrupt as its epoch `at_epoch` (0-based) starts,
    as when the machine goes away during it, then `run(resume=True)`: the resumed run's result."""
    from mmcd_model.training.trainer import Trainer

    epoch = Trainer.epoch

    def interrupted(self, e):
        if e == at_epoch:
            raise KeyboardInterrupt
        return epoch(self, e)

    monkeypatch.setattr(Trainer, "epoch", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run(False)
    monkeypatch.setattr(Trainer, "epoch", epoch)
    return run(True)


def fit_teacher_and_student(root: Path, case_c: Path, case_d: Path, preset: Path) -> None:
    """A Case C teacher in ROOT/teacher and its KD student on case D in ROOT/student, one fit
    each with `preset` (the runs eval and stress score)."""
    from mmcd_model.training import train

    train.run(train.fit_config(str(case_c), str(root / "teacher"), str(preset)))
    teacher = str(root / "teacher" / "best.pt")
    train.run(train.fit_config(str(case_d), str(root / "student"), str(preset), teacher=teacher))
