"""The generator's own ray queries give a ray caster's answers (docs/generator.md §4): the camera's
and the LiDAR's rays found by rasterising (`sim/raster.py`), the shadow rays by binning
(`sim/shadow_rays.py`), each held to Open3D's cast of the very same rays on a real frame."""

from __future__ import annotations

import numpy as np
import pytest

from mmcd_data.sim import raster, sensors, shadow_rays
from mmcd_data.sim.meshes import Mesh, VehicleShape, vehicle_mesh
from mmcd_data.sim.scenarios import build_scene
from mmcd_data.sim.sensors import ray_buffer
from mmcd_data.sim.shading import Noise, encode_jpeg, normal_table, shade_rays
from mmcd_data.sim.simulate import TrialSpec, _rigs, trial_rng

LIDAR = sensors.LidarSpec(azimuths=256)
CAMERA = sensors.CameraSpec(224, 168)


@pytest.fixture(scope="module", params=["red_light", "left_turn"])
def frame(request):
    """A posed frame of a generated scene (frame 5 of an accident-prone trial) and its rigs."""
    spec = TrialSpec(request.param, 1, 0, True, 10, 10.0, 30, LIDAR, CAMERA)
    scene_rng, _ = trial_rng(spec.seed, spec.scenario, spec.index).spawn(2)
    scene = build_scene(spec.scenario, scene_rng, True, spec.n_background, 0.1)
    traffic = scene.traffic()
    geometry = sensors.FrameGeometry(
        scene.layout.mesh, [vehicle_mesh(a.shape, a.paint, a.cargo) for a in scene.actors]
    )
    st = traffic.initial_state()
    for _ in range(5):
        st, _ = traffic.step(st, 0.1, ego_brake=False)
    x, y, yaw = traffic.poses(st)
    geometry.place(x, y, yaw)
    poses = {
        r.name: sensors.pose_matrix(x[r.actor], y[r.actor], yaw[r.actor]) for r in _rigs(scene)
    }
    return scene, geometry, _rigs(scene), poses


def _o3d(geometry, world, dirs):
    origin = np.broadcast_to(world[:3, 3].astype(np.float32), dirs.shape)
    t, prim, _ = geometry.cast(origin, dirs)
    return t, prim


def test_camera_raster_finds_what_a_ray_cast_finds(frame):
    _, geometry, rigs, poses = frame
    grid = [raster.camera_grid(CAMERA.intrinsics())]
    for r in rigs:
        world = poses[r.name] @ r.camera_mount
        dirs = sensors.rotate(CAMERA.directions(), world[:3, :3])
        t, prim = geometry.cast_from(world, grid, dirs)
        t_ref, prim_ref = _o3d(geometry, world, dirs)
        assert np.mean(prim == prim_ref) > 0.999  # only rays grazing a shared edge may differ
        both = (prim >= 0) & (prim == prim_ref)
        assert np.allclose(t[both], t_ref[both], rtol=1e-5)
        assert np.all(np.isinf(t[prim < 0]))


def test_lidar_raster_finds_what_a_ray_cast_finds(frame):
    _, geometry, rigs, poses = frame
    grids = raster.lidar_grids(*LIDAR.angles())
    for r in rigs:
        world = poses[r.name] @ r.lidar_mount
        dirs = sensors.rotate(LIDAR.directions(), world[:3, :3])
        t, prim = geometry.cast_from(world, grids, dirs)
        t_ref, prim_ref = _o3d(geometry, world, dirs)
        assert np.mean(prim == prim_ref) > 0.999
        both = (prim >= 0) & (prim == prim_ref)
        assert np.allclose(t[both], t_ref[both], rtol=1e-5)


def test_culling_chunks_changes_no_hit(frame):
    _, geometry, rigs, poses = frame
    r = rigs[0]
    for mount, dirs, grids in (
        (r.camera_mount, CAMERA.directions(), [raster.camera_grid(CAMERA.intrinsics())]),
        (r.lidar_mount, LIDAR.directions(), raster.lidar_grids(*LIDAR.angles())),
    ):
        world = poses[r.name] @ mount
        d = sensors.rotate(dirs, world[:3, :3])
        culled = geometry.cast_from(world, grids, d)
        every = raster.cast(
            geometry.vertices,
            geometry.triangles_i64,
            raster.whole(len(geometry.vertices), len(geometry.triangles)),
            world[:3, 3].astype(np.float32),
            world[:3, :3],
            grids,
            d,
        )
        assert np.array_equal(culled[1], every[1]) and np.array_equal(culled[0], every[0])


def test_shadow_rays_binned_answer_as_a_ray_cast(frame):
    scene, geometry, rigs, poses = frame
    sun = scene.lighting.sun.astype(np.float32)
    rng = np.random.default_rng(0)
    world = poses[rigs[0].name] @ rigs[0].camera_mount
    dirs = sensors.rotate(CAMERA.directions(), world[:3, :3])
    t, prim = geometry.cast_from(world, [raster.camera_grid(CAMERA.intrinsics())], dirs)
    hit = np.flatnonzero(prim >= 0)
    points = world[:3, 3] + dirs[hit] * t[hit, None]
    n = geometry.face_normals[prim[hit]]
    n = np.where((np.sum(n * dirs[hit], 1) > 0)[:, None], -n, n)
    # from the surfaces seen (nudged off them as the shading does), and from points scattered
    # through the street, including inside vehicles and buildings
    scattered = np.c_[rng.uniform(-80, 80, (20000, 2)), rng.uniform(0, 12, 20000)]
    rays = np.empty((len(hit) + len(scattered), 6), np.float32)
    rays[:, :3] = np.r_[points + n * 0.03, scattered + world[:3, 3] * [1, 1, 0]]
    rays[:, 3:] = sun
    ours = geometry.occluded_parallel(rays, 120.0)
    ref = geometry.occluded_rays(rays, 120.0)
    assert 0.05 < ref.mean() < 0.95  # both answers occur
    assert np.sum(ours != ref) <= 1e-4 * len(rays)  # only grazing rays may differ
    short = geometry.occluded_parallel(rays, 2.0)
    assert np.sum(short != geometry.occluded_rays(rays, 2.0)) <= 1e-4 * len(rays)
    assert short.sum() < ours.sum()  # the distance limit holds


def test_a_triangle_is_hit_where_its_outline_covers_the_pixel_centres():
    """One triangle across the image's centre, 10 m ahead, and a ground triangle that runs behind
    the camera (clipped at the near plane): hits and misses by pixel, distances along the rays."""
    cam = sensors.CameraSpec(40, 30, hfov_deg=90.0)
    k = cam.intrinsics()
    mesh = Mesh(
        np.array(
            [
                [10, 5, 3],
                [10, -5, 3],
                [10, 0, -3],
                [-50, 50, -1.5],
                [-50, -50, -1.5],
                [60, 0, -1.5],
            ],
            np.float32,
        ),
        np.array([[0, 1, 2], [3, 4, 5]], np.uint32),
        np.array([5, 1], np.uint8),
        np.full((2, 3), 0.5, np.float32),
    )
    car = vehicle_mesh(VehicleShape("car", 4.5, 1.8, 1.5), (0.6, 0.1, 0.1))
    geometry = sensors.FrameGeometry(mesh, [car])  # parked far out of view
    geometry.place(np.array([500.0]), np.array([500.0]), np.array([0.0]))
    world = sensors.mount(sensors.OPTICAL_TO_BODY, (0.0, 0.0, 0.0))
    dirs = sensors.rotate(cam.directions(), world[:3, :3])
    t, prim = geometry.cast_from(world, [raster.camera_grid(k)], dirs)
    t_ref, prim_ref = _o3d(geometry, world, dirs)
    assert np.array_equal(prim, prim_ref)
    assert np.allclose(t[prim >= 0], t_ref[prim >= 0], rtol=1e-6)
    seen = np.where(prim >= 0, geometry.surface[np.maximum(prim, 0)].astype(int), -1)  # by class
    assert {5, 1, -1} <= set(seen.tolist())  # the upright triangle, the ground, and sky
    centre = 15 * 40 + 20
    assert seen[centre] == 5 and abs(t[centre] - 10 / dirs[centre, 0]) < 1e-4


def test_every_ray_belongs_to_exactly_one_view():
    for azimuths in (256, 1024, 90):
        spec = sensors.LidarSpec(azimuths=azimuths)
        rays = np.concatenate([g.ray_at.ravel() for g in raster.lidar_grids(*spec.angles())])
        assert np.array_equal(np.sort(rays), np.arange(spec.channels * azimuths))
        for g in raster.lidar_grids(*spec.angles()):
            assert np.all(np.diff(g.u) > 0) and np.all(np.diff(g.w) > 0) and np.all(g.c > 0)
    g = raster.camera_grid(CAMERA.intrinsics())
    assert np.array_equal(np.sort(g.ray_at.ravel()), np.arange(CAMERA.width * CAMERA.height))


def test_shadow_rays_must_share_a_direction():
    rays = np.zeros((2, 6), np.float32)
    rays[:, 5] = 1.0
    rays[1, 3] = 0.1
    mesh_v = np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError, match="share one direction"):
        shadow_rays.occluded(mesh_v, np.array([[0, 1, 2]]), rays, 10.0)
    assert shadow_rays.occluded(mesh_v, np.array([[0, 1, 2]]), rays[:0], 10.0).shape == (0,)


def test_face_normals_and_rotate_match_numpy():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(50, 3)).astype(np.float32)
    tri = np.array([rng.choice(50, 3, replace=False) for _ in range(40)])
    e1 = v[tri[:, 1]].astype(np.float64) - v[tri[:, 0]]
    e2 = v[tri[:, 2]].astype(np.float64) - v[tri[:, 0]]
    n = np.cross(e1, e2)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert np.allclose(sensors.face_normals(v, tri), n, atol=1e-6)
    r = rng.normal(size=(3, 3))
    r32 = r.astype(np.float32)
    expected = np.stack(
        [(v[:, 0] * r32[k, 0] + v[:, 1] * r32[k, 1]) + v[:, 2] * r32[k, 2] for k in range(3)], 1
    )
    assert np.array_equal(sensors.rotate(v, r), expected)


def test_sensor_noise_is_a_standard_normal_by_table():
    table = normal_table()
    assert len(table) == 65536 and np.all(np.diff(table) > 0)
    assert abs(table.mean()) < 1e-6 and abs(table.std() - 1) < 1e-3
    assert np.allclose(table, -table[::-1], atol=1e-6)  # symmetric


def test_the_image_is_the_shaded_colour_toned_with_noise_in_bgr(frame):
    scene, geometry, rigs, poses = frame
    world = poses[rigs[0].name] @ rigs[0].camera_mount
    rays = ray_buffer(
        np.broadcast_to(world[:3, 3].astype(np.float32), (CAMERA.width * CAMERA.height, 3)),
        sensors.rotate(CAMERA.directions(), world[:3, :3]),
    )
    t, prim = geometry.cast_from(world, [raster.camera_grid(CAMERA.intrinsics())], rays[:, 3:])
    colour = shade_rays(geometry, rays, t, prim, scene.lighting)
    noise = Noise.draw(len(prim), 2.0, np.random.default_rng(2))
    bgr = shade_rays(geometry, rays, t, prim, scene.lighting, noise)
    gamma = (np.linspace(0, 1, 256) ** (1 / 1.15) * 255).round().astype(np.uint8)
    level = np.clip(colour * np.float32(255) + np.float32(0.5), 0, 255).astype(np.uint8)
    grain = normal_table()[noise.draws] * np.float32(2.0) + gamma[level].astype(np.float32)
    expected = np.clip(grain + np.float32(0.5), 0, 255).astype(np.uint8)[:, ::-1]
    # the colour rounded to float32 first, as the colour pass stores it: equal but for a pixel or
    # two where that rounding crosses a level
    assert np.mean(bgr == expected) > 0.9999
    jpeg = encode_jpeg(bgr.reshape(CAMERA.height, CAMERA.width, 3), 90)
    assert jpeg[:2] == b"\xff\xd8"  # a JPEG


def test_lidar_returns_are_the_spec_formula(frame):
    """The compiled returns against the formula written out in numpy, bit for bit."""
    _, geometry, rigs, poses = frame
    r = rigs[1]
    world = poses[r.name] @ r.lidar_mount
    dirs = sensors.rotate(LIDAR.directions(), world[:3, :3])
    t, prim = geometry.cast_from(world, raster.lidar_grids(*LIDAR.angles()), dirs)
    points, actor = sensors.lidar_points(
        LIDAR, LIDAR.directions(), t, prim, dirs, geometry, r.actor, np.random.default_rng(5)
    )
    rng = np.random.default_rng(5)
    hit_actor = np.where(prim >= 0, geometry.actor[np.maximum(prim, 0)], sensors.NO_ACTOR)
    keep = (prim >= 0) & (t <= LIDAR.max_range_m) & (hit_actor != r.actor)
    kept = np.flatnonzero(keep & (rng.random(len(t)) >= LIDAR.dropout))
    t_k = t[kept] + rng.normal(0.0, LIDAR.range_noise_m, len(kept))
    normals = geometry.face_normals[prim[kept]]
    cos_inc = np.abs(np.sum(normals * dirs[kept], 1, dtype=np.float32))
    inten = geometry.reflectivity[prim[kept]] * (np.float32(0.3) + np.float32(0.7) * cos_inc)
    inten = np.clip(inten + rng.normal(0.0, LIDAR.intensity_noise, len(kept)), 0.0, 1.0)
    expected = np.c_[LIDAR.directions()[kept] * t_k[:, None], inten].astype(np.float32)
    assert len(kept) > 1000 and np.array_equal(actor, hit_actor[kept])
    assert np.allclose(points, expected, rtol=0, atol=1e-6)
    assert np.array_equal(points[:, :3], expected[:, :3])  # the geometry to the bit
