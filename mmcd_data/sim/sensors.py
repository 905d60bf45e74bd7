"""LiDAR and pinhole camera, ray cast against the frame's triangle meshes with Open3D.

One `RaycastingScene` per frame holds the static world and every vehicle at its pose; all agents'
LiDAR and camera rays go through it in one batch, so occlusion is exact: a truck between the ego
and a car stops the ego's rays (docs/generator.md §4). Each triangle knows its actor, so the hits on
the hazard are counted, not estimated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from mmcd_data.sim.meshes import EMISSIVE, REFLECTIVITY, Mesh, VehicleShape
from mmcd_data.trial import CameraIntrinsics

NO_ACTOR = -1  # the static world


@dataclass(frozen=True)
class LidarSpec:
    """Spinning LiDAR; defaults of docs/generator.md §4 (32 × 1024, +10°…−30°, 100 m)."""

    channels: int = 32
    # docs/generator.md §4; `mmcd-data generate` records 256 by default to fit its disk budget
    azimuths: int = 1024
    elevation_max_deg: float = 10.0
    elevation_min_deg: float = -30.0
    max_range_m: float = 100.0
    range_noise_m: float = 0.02
    dropout: float = 0.03  # fraction of returns lost (dark or specular spots, weather)
    intensity_noise: float = 0.02

    def directions(self) -> np.ndarray:
        """(channels·azimuths, 3) unit rays in the sensor frame, channel-major, top channel
        first."""
        el = np.deg2rad(np.linspace(self.elevation_max_deg, self.elevation_min_deg, self.channels))
        az = np.linspace(0.0, 2 * np.pi, self.azimuths, endpoint=False)
        el, az = np.meshgrid(el, az, indexing="ij")
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(
            -1, 3
        )
        return d.astype(np.float32)


@dataclass(frozen=True)
class CameraSpec:
    width: int = 224  # the paper's input width; models that train smaller downscale
    height: int = 168
    hfov_deg: float = 90.0
    jpeg_quality: int = 90
    pixel_noise: float = 2.0  # σ of sensor noise, 8-bit levels

    def intrinsics(self) -> CameraIntrinsics:
        f = (self.width / 2) / np.tan(np.deg2rad(self.hfov_deg) / 2)
        return CameraIntrinsics(
            self.width, self.height, float(f), float(f), self.width / 2, self.height / 2
        )

    def directions(self) -> np.ndarray:
        """(H·W, 3) rays in the optical frame (z forward, x right, y down), row-major."""
        k = self.intrinsics()
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        d = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], -1).reshape(-1, 3)
        return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


DEPTH_MAX_MM = int(np.iinfo(np.uint16).max)  # 65.535 m: farther hits are recorded as 0, no return


def depth_image(spec: CameraSpec, dirs_optical: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(H, W) uint16 depth in mm (schema.DEPTH_ENCODING) from the camera's own ray cast: the hit
    distance along each unit ray times the ray's optical-axis component gives the z-depth a depth
    camera reports (CARLA's and ROS's convention, not the distance along the ray). A miss, or a hit
    beyond DEPTH_MAX_MM, is 0, as REP 118 marks pixels without a return."""
    z_mm = np.where(np.isfinite(t), t, 0.0) * dirs_optical[:, 2].astype(np.float64) * 1000.0
    z_mm = np.where((z_mm > 0) & (z_mm <= DEPTH_MAX_MM), np.rint(z_mm), 0.0)
    return z_mm.astype(np.uint16).reshape(spec.height, spec.width)


# Optical frame (z fwd, x right, y down) → ISO 8855 body axes (x fwd, y left, z up).
OPTICAL_TO_BODY = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=np.float64)


def pitch_down(deg: float) -> np.ndarray:
    """Rotation about +y by `deg`: a positive angle tilts the x axis toward the ground."""
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def mount(rotation: np.ndarray, xyz) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rotation, xyz
    return m


def vehicle_lidar_mount(shape: VehicleShape) -> np.ndarray:
    """On a 0.35 m riser: cars at the roof centre; trucks above the cab front, clear of the cargo
    box ahead (a roof-centre LiDAR on a 10 m box would see mostly its own roof)."""
    x = shape.length / 2 - 0.4 if shape.kind == "truck" else 0.0
    return mount(np.eye(3), (x, 0.0, shape.height + 0.35))


def vehicle_camera_mount(shape: VehicleShape) -> np.ndarray:
    """On a roof bar ahead of the windscreen, 3° down: a sliver of hood, the road ahead."""
    if shape.kind == "truck":
        x, z = shape.length / 2 + 0.05, 2.6
    else:
        x, z = shape.length / 2 - 0.9, shape.height
    return mount(pitch_down(3.0) @ OPTICAL_TO_BODY, (x, 0.0, z))


AERIAL_HFOV_DEG = 60.0  # the UAV's camera: narrower than a car's 90°, so cars below are not specks


def aerial_camera_mount(pitch_deg: float) -> np.ndarray:
    return mount(pitch_down(pitch_deg) @ OPTICAL_TO_BODY, (0.3, 0.0, -0.2))


def aerial_lidar_mount(pitch_deg: float) -> np.ndarray:
    """Tilted with the camera so the scan sweeps the ground beneath rather than the horizon."""
    return mount(pitch_down(pitch_deg), (0.0, 0.0, -0.3))


def rotate(vectors: np.ndarray, rotation: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """vectors @ rotation.T written out per column: a (N, 3) @ (3, 3) product through BLAS spins up
    its thread pool, which costs CPU for nothing when the workers already use every core.

    `out` (N, 3), possibly a strided view such as the direction half of a ray buffer, receives the
    result in place. Each column is (v0·r0 + v1·r1) + v2·r2, added in that order whatever `out`
    is."""
    r = rotation.astype(np.float32)
    v = vectors
    if out is None:
        out = np.empty(v.shape, np.result_type(v, r))
    for k in range(3):
        column = out[:, k]
        np.multiply(v[:, 0], r[k, 0], out=column)
        column += v[:, 1] * r[k, 1]
        column += v[:, 2] * r[k, 2]
    return out


def dot(vectors: np.ndarray, u: np.ndarray) -> np.ndarray:
    """vectors @ u without BLAS (see `rotate`)."""
    u = u.astype(np.float32)
    return vectors[:, 0] * u[0] + vectors[:, 1] * u[1] + vectors[:, 2] * u[2]


def row_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of two (N, 3) arrays: the same bits as np.sum(a * b, 1), which adds the
    three products left to right, without the reduction's per-row overhead (≈ 10× faster)."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def pose_matrix(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return mount(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), (x, y, z))


class FrameGeometry:
    """The static world plus every vehicle's mesh, re-posed each frame and cast against."""

    def __init__(self, static: Mesh, vehicles: list[Mesh]):
        self.static_vertices = static.vertices
        self.local = np.concatenate([m.vertices for m in vehicles]).astype(np.float32)
        self.vertex_actor = np.concatenate(
            [np.full(len(m.vertices), i) for i, m in enumerate(vehicles)]
        )
        offsets = np.cumsum([len(static.vertices)] + [len(m.vertices) for m in vehicles[:-1]])
        self.triangles = np.concatenate(
            [static.triangles] + [m.triangles + o for m, o in zip(vehicles, offsets)]
        ).astype(np.uint32)
        self.surface = np.concatenate([static.surface] + [m.surface for m in vehicles])
        self.albedo = np.concatenate([static.albedo] + [m.albedo for m in vehicles])
        self.actor = np.concatenate(
            [np.full(static.n_triangles, NO_ACTOR)]
            + [np.full(m.n_triangles, i) for i, m in enumerate(vehicles)]
        )
        self.reflectivity = REFLECTIVITY[self.surface]
        self.emissive = EMISSIVE[self.surface]
        self.scene: o3d.t.geometry.RaycastingScene | None = None

    def place(
        self, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, z: np.ndarray | None = None
    ) -> None:
        """Pose every mesh: yaw about +z, then (x, y, z); z is 0 for ground vehicles (the UAV
        flies)."""
        a = self.vertex_actor
        c, s = np.cos(yaw[a]), np.sin(yaw[a])
        lx, ly = self.local[:, 0], self.local[:, 1]
        lz = self.local[:, 2] if z is None else self.local[:, 2] + z[a]
        world = np.stack([c * lx - s * ly + x[a], s * lx + c * ly + y[a], lz], 1)
        vertices = np.concatenate([self.static_vertices, world.astype(np.float32)])
        scene = o3d.t.geometry.RaycastingScene(nthreads=1)
        scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(self.triangles))
        self.scene = scene

    def cast(
        self, origins: np.ndarray, directions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t_hit (inf on a miss), primitive id (-1 on a miss), unit normal) per ray."""
        return self.cast_rays(ray_buffer(origins, directions))

    def cast_rays(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`cast` for rays already packed as (N, 6) float32 origin, direction rows."""
        out = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)
        t = out["t_hit"].numpy()
        prim = out["primitive_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        return t, np.where(hit, prim, -1), out["primitive_normals"].numpy()

    def occluded(self, origins: np.ndarray, directions: np.ndarray, max_dist: float) -> np.ndarray:
        """Whether anything lies within max_dist along each (unit) ray: shadow rays."""
        rays = o3d.core.Tensor(ray_buffer(origins, directions))
        out = self.scene.test_occlusions(rays, tnear=0.0, tfar=max_dist, nthreads=1)
        return out.numpy().astype(bool)


def ray_buffer(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """(N, 6) float32 rows of origin and direction, the layout Open3D casts; `origins` has a row per
    ray (a broadcast view will do), `directions` too or is one shared (3,) vector. One fill in place
    of concatenate-then-cast, which copies twice."""
    rays = np.empty((len(origins), 6), np.float32)
    rays[:, :3], rays[:, 3:] = origins, directions
    return rays


def lidar_points(
    spec: LidarSpec,
    dirs_sensor: np.ndarray,
    t: np.ndarray,
    prim: np.ndarray,
    normals: np.ndarray,
    world_dirs: np.ndarray,
    geometry: FrameGeometry,
    self_actor: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) float32 x, y, z, intensity in the sensor frame, and the actor of each return.

    Intensity: reflectivity of the material × Lambert cosine of the incidence angle, with noise;
    returns on the agent's own body are removed as real drivers' self-filters do.
    """
    actor = np.where(prim >= 0, geometry.actor[np.maximum(prim, 0)], NO_ACTOR)
    keep = (prim >= 0) & (t <= spec.max_range_m) & (actor != self_actor)
    keep &= rng.random(len(t)) >= spec.dropout
    kept = np.flatnonzero(keep)  # row gathers by index (take) are several times faster than by mask
    t_k = t[kept] + rng.normal(
        0.0, spec.range_noise_m, len(kept)
    )  # float64 from here, as the noise
    cos_inc = np.abs(row_dot(normals.take(kept, 0), world_dirs.take(kept, 0)))
    inten = geometry.reflectivity[prim[kept]] * (0.3 + 0.7 * cos_inc)
    inten = np.clip(inten + rng.normal(0.0, spec.intensity_noise, len(inten)), 0.0, 1.0)
    points = np.empty((len(kept), 4), np.float32)
    # float64 products rounded to float32 once, as concatenating then casting did
    np.multiply(dirs_sensor.take(kept, 0), t_k[:, None], out=points[:, :3], casting="same_kind")
    points[:, 3] = inten
    return points, actor[kept]
