"""The sensors: LiDAR points lie on the cast geometry, images look like something (docs/generator.md
§4)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mmcd_data import schema
from mmcd_data.sim.meshes import SURFACE, vehicle_mesh
from mmcd_data.sim.scenarios import build_scene
from mmcd_data.sim.sensors import NO_ACTOR, CameraSpec, FrameGeometry, LidarSpec
from mmcd_data.sim.shading import shade
from mmcd_data.sim.simulate import TrialSpec, simulate, trial_rng

LIDAR = LidarSpec(azimuths=256)
CAMERA = CameraSpec(96, 72)


def _spec(scenario="red_light", frames=3, **kw) -> TrialSpec:
    return TrialSpec(
        scenario, 0, 7, True, frames, 10.0, 8, kw.get("lidar", LIDAR), kw.get("camera", CAMERA)
    )


def _frame0_geometry(spec: TrialSpec):
    """The world of frame 0, rebuilt from the trial's seed exactly as the generator builds it."""
    scene_rng, _ = trial_rng(spec.seed, spec.scenario, spec.index).spawn(2)
    scene = build_scene(
        spec.scenario, scene_rng, spec.accident, spec.n_background, 1 / spec.rate_hz
    )
    geometry = FrameGeometry(
        scene.layout.mesh, [vehicle_mesh(a.shape, a.paint, a.cargo) for a in scene.actors]
    )
    traffic = scene.traffic()
    geometry.place(*traffic.poses(traffic.initial_state()))
    return scene, geometry


@pytest.fixture(scope="module")
def trial():
    return simulate(_spec())


def test_lidar_points_lie_on_the_geometry(trial):
    spec = _spec()
    _, geometry = _frame0_geometry(spec)
    for name, agent in trial.frames[0].agents.items():
        pts = agent.lidar
        assert pts.dtype == np.float32 and pts.shape[1] == 4 and len(pts) > 1000
        rng = np.linalg.norm(pts[:, :3], axis=1)
        assert rng.max() <= spec.lidar.max_range_m + 0.2 and rng.min() > 0.5
        assert ((pts[:, 3] >= 0) & (pts[:, 3] <= 1)).all()
        sensor = agent.pose @ trial.lidar_mounts[name]
        dirs = pts[:, :3] / rng[:, None] @ sensor[:3, :3].T
        t, prim, _ = geometry.cast(np.broadcast_to(sensor[:3, 3], dirs.shape), dirs)
        # Re-casting along each point's direction hits a surface at the recorded range ± noise.
        assert np.mean(np.abs(t - rng) < 5 * spec.lidar.range_noise_m + 0.05) > 0.97, name


def test_ground_returns_at_mount_height(trial):
    for name, agent in trial.frames[0].agents.items():
        if name.startswith("uav"):
            continue
        mount_z = trial.lidar_mounts[name][2, 3]
        world_z = (
            agent.pose
            @ trial.lidar_mounts[name]
            @ np.c_[agent.lidar[:, :3], np.ones(len(agent.lidar))].T
        )[2]
        assert world_z.min() > -0.15, name  # nothing below the ground
        z = agent.lidar[:, 2]
        ground = np.abs(z + mount_z) < 0.08  # road at z = 0, seen from the mount
        assert ground.mean() > 0.2, f"{name}: only {ground.mean():.0%} of returns on the road plane"


def test_lidar_dropout_and_noise_follow_the_spec():
    quiet = simulate(_spec(frames=1, lidar=LidarSpec(azimuths=256, dropout=0.0, range_noise_m=0.0)))
    noisy = simulate(_spec(frames=1, lidar=LidarSpec(azimuths=256, dropout=0.3)))
    n_quiet = len(quiet.frames[0].agents[schema.EGO].lidar)
    n_noisy = len(noisy.frames[0].agents[schema.EGO].lidar)
    assert 0.6 < n_noisy / n_quiet < 0.8


def test_images_are_streets_not_noise(trial):
    for agent in trial.frames[0].agents.values():
        img = cv2.imdecode(np.frombuffer(agent.rgb_jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (CAMERA.height, CAMERA.width, 3)
        assert img.std() > 20  # not a flat fill
        top, bottom = (
            img[: CAMERA.height // 5].mean(axis=(0, 1)),
            img[-CAMERA.height // 5 :].mean(axis=(0, 1)),
        )
        if (
            agent.pose[2, 3] < 5
        ):  # ground vehicles: sky above (blue > red), road below (grey, darker)
            assert top[0] > top[2] or top.mean() > bottom.mean()


def test_vehicles_are_visible_and_shaded_by_part():
    spec = _spec("overtaking", frames=1)
    scene, geometry = _frame0_geometry(spec)
    traffic = scene.traffic()
    x, y, yaw = traffic.poses(traffic.initial_state())
    from mmcd_data.sim.sensors import pose_matrix, vehicle_camera_mount

    cam = CameraSpec(160, 120)
    world = pose_matrix(x[scene.ego], y[scene.ego], yaw[scene.ego]) @ vehicle_camera_mount(
        scene.actors[scene.ego].shape
    )
    dirs = cam.directions() @ world[:3, :3].T.astype(np.float32)
    origins = np.broadcast_to(world[:3, 3].astype(np.float32), dirs.shape)
    t, prim, _ = geometry.cast(origins, dirs)
    actor = np.where(prim >= 0, geometry.actor[np.maximum(prim, 0)], NO_ACTOR)
    truck = scene.overtake.truck
    assert np.mean(actor == truck) > 0.01  # the truck ahead, 8–12 m away in a 90° view
    colour = shade(geometry, origins, dirs, t, prim, scene.lighting)
    surface = np.where(prim >= 0, geometry.surface[np.maximum(prim, 0)], -1)
    body = (actor >= 0) & (surface == SURFACE["body"])
    wheel = (actor >= 0) & (surface == SURFACE["wheel"])
    sky = prim < 0
    assert body.any() and wheel.any() and sky.any()
    assert colour[wheel].mean() < colour[body].mean()  # tyres darker than paint
    assert colour[sky][:, 2].mean() > colour[sky][:, 0].mean()  # the sky is blue


def test_shadows_darken_the_ground():
    spec = _spec("left_turn", frames=1)
    scene, geometry = _frame0_geometry(spec)
    light = scene.lighting
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-30, 30, (4000, 2)), np.zeros(4000)].astype(np.float32)
    above = pts + np.array([0, 0, 50], np.float32)
    down = np.broadcast_to(np.array([0, 0, -1], np.float32), pts.shape)
    t, prim, _ = geometry.cast(above, down)
    colour = shade(geometry, above, down, t, prim, light)
    road = (
        (prim >= 0)
        & (geometry.surface[np.maximum(prim, 0)] == SURFACE["road"])
        & (np.abs(t - 50) < 0.01)
    )
    hit_pts = above + down * t[:, None]
    shadowed = geometry.occluded(
        hit_pts + [0, 0, 0.03], np.broadcast_to(light.sun, pts.shape).astype(np.float32), 120.0
    )
    assert (road & shadowed).sum() > 10 and (road & ~shadowed).sum() > 10
    assert colour[road & shadowed].mean() < 0.8 * colour[road & ~shadowed].mean()
