"""The LiDAR stage: a hazard's returns survive, the road and far clutter do not."""

from __future__ import annotations

from support import model_fixtures as fx
import numpy as np

from mmcd_model.data import loader
from mmcd_model.data.preprocess import keep_roi, voxel_downsample

ROI = (-10.0, 60.0, -40.0, 40.0, 0.3, 4.0)


def _scene(rng):
    """A collaborator's cloud in its LiDAR frame (mounted 1.8 m up): road, a car ahead, far
    clutter."""
    road = np.c_[rng.uniform(-30, 80, (4000, 2)), np.full(4000, -1.8) + rng.normal(0, 0.02, 4000)]
    hazard = np.c_[
        rng.uniform(19, 23, (60, 1)), rng.uniform(-1, 1, (60, 1)), rng.uniform(-1.5, -0.3, (60, 1))
    ]
    far = np.c_[
        rng.uniform(120, 150, (300, 1)), rng.uniform(-5, 5, (300, 1)), rng.uniform(-1, 1, (300, 1))
    ]
    xyz = np.concatenate([road, hazard, far])
    return np.c_[xyz, rng.uniform(0, 1, len(xyz))].astype(np.float32), slice(4000, 4060)


def test_roi_keeps_the_hazard_and_drops_ground_and_far_points():
    rng = np.random.default_rng(0)
    points, hazard = _scene(rng)
    # collaborator 10 m ahead of the ego, same heading; the ego's LiDAR also 1.8 m up
    to_ego = np.array(fx.pose(10.0))
    ego_mount = np.array(fx.lidar_mount(1.8))
    kept = keep_roi(points, ego_mount @ to_ego, ROI)
    assert len(kept) == 60 and np.array_equal(
        kept, points[hazard]
    )  # every hazard return, unchanged
    # after sampling a 512-point budget from the raw cloud, the hazard would keep ~7 of its 60
    sampled = loader.sample_points(points, 512, "k/cav1")
    inside = (sampled[:, 0] > 18.9) & (sampled[:, 0] < 23.1) & (sampled[:, 2] > -1.6)
    assert inside.sum() < 20
    assert len(keep_roi(points, ego_mount @ to_ego, ())) == len(points)  # no ROI: the raw cloud


def test_roi_is_applied_in_the_decoder(tmp_path):
    from mmcd_model.data.case_folder import open_split
    from mmcd_model.nets.config import ModelConfig

    split = open_split(fx.write_case(tmp_path, "C") / "train")
    # fixture brake frames have their cluster ~4 m ahead, drive frames ~40 m ahead and 10 m left
    near = (-10.0, 15.0, -5.0, 5.0, -50.0, 50.0)
    mcfg = ModelConfig(image_size=32, lidar_points=64, keypoints=(32, 16), lidar_roi=near)
    batch = loader.collate(
        list(loader.decoded([str(s.path) for s in split.shards], loader.spec_for(mcfg)))
    )
    ego = batch["lidar"][:, 0]
    brake = batch["brake"] > 0.5
    assert (ego[brake][..., 0].abs() < 12).all()  # kept: the near cluster
    assert (ego[~brake] == 0).all()  # nothing of the far cluster in the box: an empty cloud


def test_voxel_grid_evens_out_density():
    dense = np.c_[np.random.default_rng(1).uniform(0, 1, (500, 3)), np.zeros(500)].astype(
        np.float32
    )  # a near wall
    sparse = np.array([[30.0, 0, 0, 0], [30.0, 2, 0, 0], [30.0, 4, 0, 0]], np.float32)  # a far car
    kept = voxel_downsample(np.concatenate([dense, sparse]), 0.5)
    assert len(kept) <= 8 + 3 and all(
        any((kept == p).all(1)) for p in sparse
    )  # ≤ 8 cells of the wall
    assert len(voxel_downsample(dense, 0.0)) == 500
