"""Auxiliary perception targets (mmcd_data.dataset.view_targets) from a sample's ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from mmcd_data import schema
from mmcd_data.dataset.view_targets import MIN_PIXELS, box_centre_in_image, sample_targets
from mmcd_data.sim.sensors import OPTICAL_TO_BODY, mount

CAMERA = {"width": 200, "height": 100, "fx": 100.0, "fy": 100.0, "cx": 100.0, "cy": 50.0}
CAMERA_MOUNT = mount(OPTICAL_TO_BODY, (0.0, 0.0, 1.5))  # level, 1.5 m up


def _pose(x: float, y: float, yaw: float = 0.0) -> list:
    m = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:2, 3] = (x, y)
    return m.tolist()


def _meta(box: dict | None, pixels: dict[str, int]) -> dict:
    agents = {"ego": _pose(0.0, 0.0), "cav1": _pose(10.0, 5.0, np.pi / 2)}
    meta = {
        "agents": {
            a: {"pose": p, "camera": CAMERA, "camera_mount": CAMERA_MOUNT.tolist()}
            for a, p in agents.items()
        },
        "hazard": {
            "actor": 3,
            "agents": {a: {"pixels": n, "lidar_returns": 0} for a, n in pixels.items()},
        },
    }
    if box is not None:
        meta[schema.META_HAZARD_ACTOR] = box
    return meta


def _box(x: float, y: float, z: float = 1.5) -> dict:
    return {
        "id": 3,
        "class": "car",
        "center": [x, y, z],
        "size": [0.2, 0.2, 0.2],
        "yaw": 0.0,
        "velocity": [0.0, -5.0, 0.0],
    }


def test_a_box_straight_ahead_lands_at_the_image_centre_and_one_to_the_right_right_of_it():
    world_from_camera = np.asarray(CAMERA_MOUNT)
    u, v = box_centre_in_image(_box(20.0, 0.0), world_from_camera, CAMERA)
    assert (u, v) == pytest.approx((0.5, 0.5), abs=1e-6)
    # 5 m to the right (−y) at 20 m: x_cam = 5, u = cx + fx · 5 / 20 = 125 px of 200
    u, v = box_centre_in_image(_box(20.0, -5.0), world_from_camera, CAMERA)
    assert (u, v) == pytest.approx((0.625, 0.5), abs=1e-4)  # the box has depth: ±0.1 m
    # 1 m above the camera: v = cy − fy · 1 / 20 = 45 px of 100
    assert box_centre_in_image(_box(20.0, 0.0, 2.5), world_from_camera, CAMERA)[1] == pytest.approx(
        0.45, abs=1e-4
    )
    assert (
        box_centre_in_image(_box(-20.0, 0.0), world_from_camera, CAMERA) is None
    )  # behind the camera


def test_sample_targets_per_view_follow_pixels_and_pose():
    # cav1 stands at (10, 5) facing +y: the hazard at (10, 25) is 20 m straight ahead of it.
    meta = _meta(_box(10.0, 25.0), {"ego": 0, "cav1": 400})
    t = sample_targets(meta, ["ego", "cav1"], views=3)
    assert t.available and t.hazard_seen
    assert t.in_view.tolist() == [False, True, False]
    assert t.centre[1] == pytest.approx((0.5, 0.5), abs=1e-5) and t.centre[0].tolist() == [0.0, 0.0]
    # the ego faces +x: the hazard is 10 m ahead, 25 m to its left, moving at −5 m/s in y
    assert t.hazard_ego == pytest.approx([10.0, 25.0, 0.0, -5.0], abs=1e-4)


def test_an_occluded_hazard_is_not_in_view_even_where_it_projects():
    """Straight ahead of the ego, but the recorded pixels say it is hidden (a truck in between)."""
    t = sample_targets(
        _meta(_box(20.0, 0.0), {"ego": MIN_PIXELS - 1, "cav1": 0}), ["ego", "cav1"], views=2
    )
    assert t.available and not t.hazard_seen and not t.in_view.any()
    assert t.hazard_ego.tolist() == [0.0, 0.0, 0.0, 0.0]  # no view sees it: nothing to regress


def test_a_source_without_hazard_ground_truth_has_no_targets():
    t = sample_targets(_meta(None, {"ego": 500}), ["ego", "cav1"], views=2)
    assert not t.available and not t.in_view.any() and not t.hazard_seen


def test_the_probe_s_ideal_rgb_features_follow_the_targets_and_the_slots():
    """`rgb_boxes` of the learnability probe: per slot present, in view, (u, v), x, y, cos, sin."""
    from mmcd_data.probe.features import rgb_box_slots

    meta = _meta(_box(10.0, 25.0), {"ego": 0, "cav1": 400})
    sample = {schema.member(schema.MEMBER_RGB, a): b"jpeg" for a in ("ego", "cav1")}
    x = rgb_box_slots(sample, meta, ["ego", "cav1", "cav2"], "here").reshape(3, 8)
    assert x[0].tolist() == [
        1.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        1.0,
        0.0,
    ]  # the ego: present, hazard not in view
    assert x[1] == pytest.approx(
        [1.0, 1.0, 0.5, 0.5, 10.0, 5.0, 0.0, 1.0], abs=1e-5
    )  # cav1 faces +y
    assert x[2].tolist() == [0.0] * 8  # no cav2 in this sample


def _actors_meta(returns: dict[int, dict[str, int]]) -> dict:
    """The ego at the origin facing +x and cav1 at (10, 5) facing +y, with cameras; actors: the
    ego's own body (id 0), a car 20 m ahead of the ego (1), one 20 m ahead of cav1 (2) and one
    behind the ego (3), each with the LiDAR returns given per agent."""
    meta = _meta(None, {})
    del meta["hazard"]
    centres = {0: (0.0, 0.0), 1: (20.0, 0.0), 2: (10.0, 25.0), 3: (-20.0, 0.0)}
    meta[schema.META_ACTORS] = [
        {
            **_box(*centres[i], z=1.5),
            "id": i,
            "size": [4.0, 2.0, 1.5],
            "velocity": [float(i), 0.0, 0.0],
            schema.META_LIDAR_RETURNS: {"ego": 0, "cav1": 0} | returns.get(i, {}),
        }
        for i in centres
    ]
    return meta


def test_vehicle_targets_keep_what_each_view_sees_nearest_first_and_place_it_around_the_ego():
    from mmcd_data.dataset.view_targets import MIN_RETURNS, vehicle_targets

    meta = _actors_meta(
        {
            0: {
                "ego": 500,
                "cav1": 50,
            },  # the ego's own body (its hood in its camera); cav1 has it behind
            1: {"ego": 40, "cav1": 10},  # 20 m ahead of the ego; behind cav1, which faces +y
            2: {
                "cav1": 80,
                "ego": 60,
            },  # 20 m ahead of cav1; 25 m left of the ego, out of its image
            3: {"ego": 90},  # behind the ego's camera
        }
    )
    t = vehicle_targets(meta, ["ego", "cav1"], views=3)
    assert t.available and t.known.tolist() == [True, True, False]
    assert t.valid.sum(1).tolist() == [1, 1, 0]  # the ego sees car 1, cav1 car 2
    assert t.centre[0, 0] == pytest.approx((0.5, 0.5), abs=1e-5)
    assert t.centre[1, 0] == pytest.approx((0.5, 0.5), abs=1e-5)
    # around the ego: the cars some view sees, the ego's own body left out, nearest first
    placed = t.ego_state[t.ego_valid]
    assert placed[:, 0].tolist() == pytest.approx([20.0, 10.0], abs=1e-4)
    assert placed[0, 2] == pytest.approx(1.0) and placed[1, 2] == pytest.approx(2.0)

    hidden = _actors_meta({1: {"ego": MIN_RETURNS - 1}})  # straight ahead, but behind a truck
    t = vehicle_targets(hidden, ["ego", "cav1"], views=2)
    assert t.known.all() and not t.valid.any() and not t.ego_valid.any()


def test_vehicle_targets_need_the_actors_and_the_agent_s_lidar_count():
    from mmcd_data.dataset.view_targets import vehicle_targets

    bare = _meta(None, {})
    t = vehicle_targets(bare, ["ego", "cav1"], views=2)
    assert not t.available and not t.known.any() and not t.valid.any()
    meta = _actors_meta({1: {"ego": 40}})
    for actor in meta[schema.META_ACTORS]:
        del actor[schema.META_LIDAR_RETURNS]["cav1"]  # cav1 has no LiDAR: its view is unknown
    t = vehicle_targets(meta, ["ego", "cav1"], views=2)
    assert t.available and t.known.tolist() == [True, False] and t.valid.sum() == 1
