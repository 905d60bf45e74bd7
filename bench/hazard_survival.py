"""How much of the hazard survives each stage on its way to the model input (brake frames only).

    python bench/hazard_survival.py --data DATASET/cases/C/train [--preset cpu] [--every 3]

For every brake frame whose meta.json has a `hazard_actor` box (world frame), per agent:
LiDAR returns on the hazard as the generator recorded them (`hazard.agents.*.lidar_returns`),
after ingest's point budget (returns of the stored cloud inside the box), after the loader
(the model's input cloud: the LiDAR stage, if the preset has one, and the point budget), after
each keypoint stage (farthest-point keypoints inside the box), and the camera pixels after resizing
(the best collaborator's recorded pixel count × the area ratio of the resize). Compared:
"before" = the cpu preset's model sizes as they were without a LiDAR stage (64 px square,
1024 points → 256 → 64 keypoints),
"after" = the given preset. Per stage: the median over brake frames of the best collaborator's
count and of the ego's, and the share of brake frames where some collaborator keeps ≥ 5 returns.
Ends with one JSON line.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import harness  # a sibling in bench/
import numpy as np
import torch

from mmcd_data import schema
from mmcd_data.dataset import sample_meta
from mmcd_model.data import loader
from mmcd_model.data.case_folder import open_split
from mmcd_model.data.preprocess import keep_roi, voxel_downsample
from mmcd_model.nets.config import ModelConfig
from mmcd_model.nets.lidar import farthest_point_sample
from mmcd_model.training import train

BEFORE = dict(
    image_size=64,
    image_height=0,
    lidar_points=1024,
    keypoints=(256, 64),
    lidar_roi=(),
    lidar_voxel=0.0,
)
CAMERA = (168, 224)  # the generator's default camera, H × W
MARGIN_M = 0.2  # box tolerance for returns on the surface
GROUND_M = 0.15  # returns below this height (world z, a flat road at 0) are road, not hazard


def in_box(xyz_world: np.ndarray, box: dict) -> np.ndarray:
    c, (length, w, h), yaw = np.asarray(box["center"], float), box["size"], float(box["yaw"])
    d = xyz_world - c
    cos, sin = np.cos(-yaw), np.sin(-yaw)
    x, y = cos * d[:, 0] - sin * d[:, 1], sin * d[:, 0] + cos * d[:, 1]
    # the centre may be the box's middle or its base: accept either vertical extent
    z_lo, z_hi = min(-h / 2, 0.0) - MARGIN_M, max(h / 2, h) + MARGIN_M
    inside = (
        (np.abs(x) <= length / 2 + MARGIN_M)
        & (np.abs(y) <= w / 2 + MARGIN_M)
        & (d[:, 2] >= z_lo)
        & (d[:, 2] <= z_hi)
    )
    return inside & (xyz_world[:, 2] > GROUND_M)


def world_of(meta: dict, agent: str, where: str) -> np.ndarray:
    pose = sample_meta.agent_matrix(meta, agent, schema.META_POSE, where)
    return pose @ sample_meta.agent_matrix(meta, agent, schema.META_LIDAR_MOUNT, where)


def counts(
    points: np.ndarray,
    to_world: np.ndarray,
    box: dict,
    mcfg: ModelConfig,
    ego_ground: np.ndarray,
    to_ego: np.ndarray,
    key: str,
) -> list[int]:
    """Hazard returns: stored, model input, then each keypoint stage."""

    def hits(p: np.ndarray) -> int:
        return (
            int(in_box(p[:, :3] @ to_world[:3, :3].T + to_world[:3, 3], box).sum()) if len(p) else 0
        )

    stored = hits(points)
    staged = voxel_downsample(
        keep_roi(points, ego_ground @ to_ego, mcfg.lidar_roi), mcfg.lidar_voxel
    )
    sampled = loader.sample_points(staged, mcfg.lidar_points, key)
    out = [stored, hits(sampled)]
    xyz = torch.from_numpy(sampled[:, :3]).unsqueeze(0)
    for k in mcfg.keypoints:  # FPS of each stage on the previous stage's keypoints
        xyz = xyz[:, farthest_point_sample(xyz, k)[0]]
        out.append(hits(xyz[0].numpy()))
    return out


def survey(split, mcfg: ModelConfig, every: int) -> dict:
    spec = loader.spec_for(replace(mcfg, use_rgb=False))
    best, ego, pixels, frames, missing = [], [], [], 0, 0
    scale = (mcfg.image_shape[0] * mcfg.image_shape[1]) / (CAMERA[0] * CAMERA[1])
    for i, raw in enumerate(loader.raw_samples([str(s.path) for s in split.shards], spec)):
        if raw[schema.MEMBER_BRAKE].strip() != b"1" or i % every:
            continue
        where = raw["__key__"]
        meta = sample_meta.decode(raw[schema.MEMBER_META], where)
        box = meta.get(schema.META_HAZARD_ACTOR)
        if box is None:
            missing += 1
            continue
        frames += 1
        recorded = meta.get(schema.META_HAZARD, {}).get("agents", {})
        ego_ground = sample_meta.agent_matrix(meta, schema.EGO, schema.META_LIDAR_MOUNT, where)
        per_agent, frame_pixels = {}, []
        for agent in sample_meta.agents(meta):
            npy = raw.get(schema.member(schema.MEMBER_LIDAR, agent))
            if npy is None:
                continue
            pts = loader.decode_points(npy, agent)
            to_ego = loader.lidar_to_ego(meta, agent, True, agent).astype(float)
            sensor = int(recorded.get(agent, {}).get("lidar_returns", 0))
            per_agent[agent] = [
                sensor,
                *counts(
                    pts,
                    world_of(meta, agent, where),
                    box,
                    mcfg,
                    ego_ground,
                    to_ego,
                    f"{where}/{agent}",
                ),
            ]
            if agent != schema.EGO:
                frame_pixels.append(recorded.get(agent, {}).get("pixels", 0) * scale)
        pixels.append(max(frame_pixels, default=0.0))
        collab = [v for a, v in per_agent.items() if a != schema.EGO] or [
            [0] * (3 + len(mcfg.keypoints))
        ]
        best.append(np.max(np.asarray(collab), axis=0))
        ego.append(per_agent.get(schema.EGO, [0] * (3 + len(mcfg.keypoints))))
    if frames == 0:
        raise SystemExit(
            f"{split.folder}: no brake frame has a hazard_actor box ({missing} without one): "
            "this dataset predates the hazard box"
        )
    best, ego = np.asarray(best), np.asarray(ego)
    return {
        "frames": frames,
        "median_best_collaborator": np.median(best, axis=0).tolist(),
        "median_ego": np.median(ego, axis=0).tolist(),
        "share_collaborator_ge5": (best >= 5).mean(axis=0).tolist(),
        "median_collaborator_pixels": float(np.median(pixels)),
    }


def main() -> None:
    ap = harness.parser(__doc__)
    ap.add_argument(
        "--data", type=Path, required=True, help="a case C split folder, e.g. DATASET/cases/C/train"
    )
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--every", type=int, default=3, help="use every n-th brake frame")
    args = ap.parse_args()
    split = open_split(args.data)
    cfg = train.fit_config(str(args.data), "unused", args.preset)
    after = train.model_config(cfg, split.case)
    before = replace(after, **BEFORE)
    stages = [
        "sensor (generator)",
        "stored (ingest)",
        "model input (loader)",
        *[f"keypoints {k} / {k2}" for k, k2 in zip(before.keypoints, after.keypoints)],
    ]
    result = {
        "before": survey(split, before, args.every),
        "after": survey(split, after, args.every),
    }
    print(
        f"brake frames: {result['after']['frames']}; hazard LiDAR returns, "
        f"median of the best collaborator "
        f"(ego), share of frames with a collaborator ≥ 5"
    )
    print(f"{'stage':<26} {'before':>22} {'after':>22}")
    for i, name in enumerate(stages):
        cells = [
            f"{r['median_best_collaborator'][i]:.0f} ({r['median_ego'][i]:.0f}) "
            f"{r['share_collaborator_ge5'][i]:.2f}"
            for r in (result["before"], result["after"])
        ]
        print(f"{name:<26} {cells[0]:>22} {cells[1]:>22}")
    px = [result[k]["median_collaborator_pixels"] for k in ("before", "after")]
    print(f"{'camera px (best collab.)':<26} {px[0]:>22.0f} {px[1]:>22.0f}")
    harness.finish(
        {"bench": "hazard_survival", "data": str(args.data), "preset": args.preset, **result}
    )


if __name__ == "__main__":
    main()
