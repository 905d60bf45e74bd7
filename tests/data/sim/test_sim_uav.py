"""The aerial collaborator exists (a mesh others' rays hit) and moves (station keeping with
drift)."""

from __future__ import annotations

import numpy as np

from mmcd_data.sim import sensors
from mmcd_data.sim.generate import GenerateConfig, trial_specs
from mmcd_data.sim.meshes import quad_z
from mmcd_data.sim.sensors import CameraSpec
from mmcd_data.sim.simulate import simulate
from mmcd_data.sim.uav import SPAN_M, Drift, uav_mesh


def test_drift_rate_is_the_derivative_of_the_offset():
    drift = Drift.draw(np.random.default_rng(3))
    t, h = 2.3, 1e-5
    numeric = (drift.offset(t + h) - drift.offset(t - h)) / (2 * h)
    assert np.allclose(numeric, drift.rate(t), atol=1e-6)
    assert 0.5 <= max(drift.amplitude[:2]) <= 2.0


def test_a_ray_from_below_hits_the_uav_mesh():
    ground = quad_z(-50, 50, -50, 50, 0.0, "road", (0.3, 0.3, 0.3))
    geometry = sensors.FrameGeometry(ground, [uav_mesh()])
    geometry.place(np.array([5.0]), np.array([-2.0]), np.array([0.4]), np.array([25.0]))
    up = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], np.float32)
    t, prim, _ = geometry.cast(
        np.array([[5.0, -2.0, 1.0], [5.0 + SPAN_M, -2.0, 1.0]], np.float32), up
    )
    assert (
        geometry.actor[prim[0]] == 0 and abs(t[0] - (25.0 - 0.25 - 1.0)) < 1e-3
    )  # the pod's underside
    assert prim[1] == -1  # beside it: open sky


def test_uav_holds_station_with_drift_and_is_in_the_ground_truth():
    cfg = GenerateConfig(
        out="unused",
        scenarios=("aerial_left_turn",),
        trials=1,
        frames=20,
        background=2,
        camera=CameraSpec(48, 36),
        accident=True,
        progress=False,
    )
    trial = simulate(trial_specs(cfg)[0])
    xyz = np.array([f.agents["uav1"].pose[:3, 3] for f in trial.frames])
    moved = np.linalg.norm(xyz - xyz[0], axis=1)
    assert 0.02 < moved.max() < 5.0  # it wanders, and stays on station
    assert 20.0 <= xyz[:, 2].min() and xyz[:, 2].max() <= 32.5
    for f in trial.frames:
        (uav,) = [a for a in f.actors["actors"] if a["class"] == "uav"]
        pose = f.agents["uav1"].pose
        assert np.allclose(uav["center"][:2], pose[:2, 3], atol=0.01)
        assert abs(np.linalg.norm(uav["velocity"]) - f.agents["uav1"].speed) < 1e-3
        assert f.hazard["agents"]["uav1"]["lidar_returns"] >= 0
    assert (
        trial.cameras["uav1"].fx < trial.cameras["ego"].fx * 2
        and trial.cameras["uav1"].fx > trial.cameras["ego"].fx
    )


def test_the_left_turn_uav_sees_the_whole_stretch_where_the_platoon_waits_for_the_ego():
    """While the ego waits to turn, the oncoming platoon is 10–37 m east of the junction on the
    lane at y = 5.25 m (BENCHMARKS.md, "Witnesses and braking"). For every draw of the station
    (position, height, pitch; drift left out, it moves the UAV by at most 2 m), at least 12.5–32 m
    of that stretch, at a car's mid-height, projects inside the UAV camera's image (the station's
    ±3 m and its height move the ends; most draws cover all of it)."""
    from mmcd_data.dataset.view_targets import project
    from mmcd_data.sim.scenarios import build_scene

    cam = CameraSpec(hfov_deg=sensors.AERIAL_HFOV_DEG).intrinsics()
    k = cam.matrix()
    lane = np.column_stack([np.linspace(12.5, 32, 40), np.full(40, 5.25), np.full(40, 0.75)])
    for seed in range(24):
        scene = build_scene(
            "aerial_left_turn", np.random.default_rng(seed), True, n_background=0, dt=0.1
        )
        h = scene.hover
        world_from_camera = sensors.pose_matrix(h.x, h.y, h.yaw, h.z) @ (
            sensors.aerial_camera_mount(h.pitch_deg)
        )
        uv, front = project(lane, world_from_camera, k)
        assert front.all(), (seed, h)
        inside = (
            (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        )
        assert inside.all(), (seed, h, uv[~inside])
