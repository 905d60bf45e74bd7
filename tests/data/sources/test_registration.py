"""A depth camera registered to the camera by reprojection (mmcd_data/sources/registration.py), on
scenes of known geometry: a wall at a known distance, and single returns that must land at a known
pixel and depth."""

from __future__ import annotations

import numpy as np
import pytest

from mmcd_data.geometry.quaternion import pose_from_xyz_yaw
from mmcd_data.sources.registration import register_depth
from mmcd_data.trial import CameraIntrinsics

# optical (z forward, x right, y down) → body (x forward, y left, z up)
OPTICAL_TO_BODY = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)
CAMERA_MOUNT = pose_from_xyz_yaw(1.0, 0.0, 1.6, 0.0) @ OPTICAL_TO_BODY


def pinhole(w: int, h: int) -> CameraIntrinsics:
    """A 90° horizontal field of view, principal point at the image centre (CARLA's cameras)."""
    return CameraIntrinsics(w, h, w / 2, w / 2, w / 2, h / 2)


def shifted(mount: np.ndarray, x: float = 0.0, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    """`mount` moved by (x, y, z) along its own (optical) axes."""
    move = np.eye(4)
    move[:3, 3] = (x, y, z)
    return mount @ move


def test_same_camera_is_the_identity_and_no_return_stays_no_depth():
    rng = np.random.default_rng(0)
    depth = rng.integers(500, 60_000, (48, 64)).astype(np.uint16)
    depth[rng.random(depth.shape) < 0.2] = 0  # no return
    cam = pinhole(64, 48)
    assert np.array_equal(register_depth(depth, cam, CAMERA_MOUNT, cam, CAMERA_MOUNT), depth)


def test_a_coarse_depth_camera_fills_the_camera_with_the_wall():
    """80 × 60 beside 160 × 120, the same mount: a wall 10 m ahead is 10 m at every camera pixel
    (each depth pixel covers its 2 × 2 camera pixels, none is left empty)."""
    wall = np.full((60, 80), 10_000, np.uint16)
    out = register_depth(wall, pinhole(80, 60), CAMERA_MOUNT, pinhole(160, 120), CAMERA_MOUNT)
    assert out.shape == (120, 160) and np.all(out == 10_000)


def test_a_depth_camera_behind_the_camera_sees_the_wall_nearer_from_the_camera():
    """0.5 m behind: the wall 8 m from the depth camera is 7.5 m from the camera, everywhere (the
    depth camera's wider view at the wall covers the camera's)."""
    wall = np.full((60, 80), 8_000, np.uint16)
    behind = shifted(CAMERA_MOUNT, z=-0.5)
    out = register_depth(wall, pinhole(80, 60), behind, pinhole(160, 120), CAMERA_MOUNT)
    assert np.all(out == 7_500)


def test_a_depth_camera_to_the_left_leaves_the_right_edge_without_depth():
    """0.5 m to the left (optical −x), a wall 10 m ahead: the depth camera's view ends 9.5 m right
    of the camera's axis, pixel u = 80 + 80 · 9.5 / 10 = 156; the camera pixels right of it have no
    return (0), the rest 10 m."""
    wall = np.full((60, 80), 10_000, np.uint16)
    left = shifted(CAMERA_MOUNT, x=-0.5)
    out = register_depth(wall, pinhole(80, 60), left, pinhole(160, 120), CAMERA_MOUNT)
    assert np.all(out[:, :156] == 10_000) and np.all(out[:, 156:] == 0)


def test_one_return_lands_at_its_pixel_and_depth():
    """A return at depth pixel (20, 10), 5 m: in the depth camera's optical frame it is at
    ((20.5 − 32) / 32 · 5, (10.5 − 24) / 32 · 5, 5); the depth camera sits 0.3 m right of the
    camera, so the camera sees it at x + 0.3, pixel u = 32 + 32 · x / 5 = 22.42 → 22, v = 10.5 →
    10, depth 5 m; nothing else has depth."""
    depth = np.zeros((48, 64), np.uint16)
    depth[10, 20] = 5_000
    cam = pinhole(64, 48)
    out = register_depth(depth, cam, shifted(CAMERA_MOUNT, x=0.3), cam, CAMERA_MOUNT)
    x = (20.5 - 32) / 32 * 5.0 + 0.3
    assert int(32 + 32 * x / 5.0) == 22
    assert out[10, 22] == 5_000 and np.count_nonzero(out) == 1


def test_a_turned_depth_camera_places_a_return_through_both_mounts():
    """A depth camera 1 m behind and 0.4 m above the camera, turned 10° left, with other
    intrinsics: the return's world point, projected by the camera, gives the pixel and depth."""
    dcam, cam = CameraIntrinsics(100, 80, 60.0, 62.0, 47.0, 41.0), pinhole(160, 120)
    turned = pose_from_xyz_yaw(0.0, 0.0, 2.0, np.radians(10.0)) @ OPTICAL_TO_BODY
    depth = np.zeros((80, 100), np.uint16)
    u, v, z = 63, 30, 12.345
    depth[v, u] = round(z * 1000)
    out = register_depth(depth, dcam, turned, cam, CAMERA_MOUNT)
    p = np.array([(u + 0.5 - dcam.cx) / dcam.fx * z, (v + 0.5 - dcam.cy) / dcam.fy * z, z, 1.0])
    q = np.linalg.inv(CAMERA_MOUNT) @ turned @ p
    pu, pv = cam.fx * q[0] / q[2] + cam.cx, cam.fy * q[1] / q[2] + cam.cy
    assert out[int(pv), int(pu)] == round(q[2] * 1000)
    hit_v, hit_u = np.nonzero(out)  # its footprint: the pixel and at most its neighbours
    assert np.all(np.abs(hit_u - int(pu)) <= 1) and np.all(np.abs(hit_v - int(pv)) <= 1)
    assert set(out[hit_v, hit_u].tolist()) == {round(q[2] * 1000)}


def test_the_nearest_return_wins_a_camera_pixel():
    """A depth camera twice as fine: four returns fall on each camera pixel; the nearest is
    kept (the surface the camera sees), a pixel all of whose returns are missing stays 0."""
    depth = np.full((96, 128), 9_000, np.uint16)
    depth[20, 41] = 3_000  # one of the four under camera pixel (10, 20)
    depth[40:42, 60:62] = 0  # all four under camera pixel (20, 30)
    out = register_depth(depth, pinhole(128, 96), CAMERA_MOUNT, pinhole(64, 48), CAMERA_MOUNT)
    assert out[10, 20] == 3_000 and out[20, 30] == 0
    assert np.count_nonzero(out == 9_000) == 64 * 48 - 2


def test_a_depth_image_that_is_not_its_calibration_size_is_refused():
    with pytest.raises(ValueError, match="depth image is 80x60, its calibration says 64x48"):
        register_depth(
            np.ones((60, 80), np.uint16),
            pinhole(64, 48),
            CAMERA_MOUNT,
            pinhole(64, 48),
            CAMERA_MOUNT,
        )
