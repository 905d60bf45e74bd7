"""LiDAR and pinhole camera, and the frame's triangle meshes their rays meet.

`FrameGeometry` holds the static world and every vehicle at its pose each frame; every agent's
rays meet all of it, so occlusion is exact: a truck between the ego and a car stops the ego's
rays (docs/generator.md §4). A sensor's rays are answered by rasterising from its centre
(`raster.py`), shadow rays by binning (`shadow_rays.py`), any other ray by Open3D's ray caster.
Each triangle knows its actor, so the hits on the hazard are counted, not estimated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import open3d as o3d

from mmcd_data.sim import raster, shadow_rays
from mmcd_data.sim.meshes import EMISSIVE, REFLECTIVITY, Mesh, VehicleShape
from mmcd_data.trial import CameraIntrinsics

NO_ACTOR = -1  # the static world
STATIC_CHUNK_M = 40.0  # side of the squares the static world is cut into for culling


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

    def angles(self) -> tuple[np.ndarray, np.ndarray]:
        """(elevation of each channel, top first; azimuth of each step from +x toward +y), rad."""
        el = np.deg2rad(np.linspace(self.elevation_max_deg, self.elevation_min_deg, self.channels))
        return el, np.linspace(0.0, 2 * np.pi, self.azimuths, endpoint=False)

    def directions(self) -> np.ndarray:
        """(channels·azimuths, 3) unit rays in the sensor frame, channel-major, top channel
        first."""
        el, az = np.meshgrid(*self.angles(), indexing="ij")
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
    """vectors @ rotation.T, in the precision of `vectors` with the rotation rounded to float32,
    each column (v0·r0 + v1·r1) + v2·r2 added in that order (compiled: no BLAS thread pool, which
    costs CPU for nothing when the workers already use every core).

    `out` (N, 3), possibly a strided view such as the direction half of a ray buffer, receives the
    result in place."""
    if out is None:
        out = np.empty(vectors.shape, np.result_type(vectors, np.float32))
    _rotate(vectors, rotation.astype(np.float32), out)
    return out


@numba.njit(cache=True, nogil=True)
def hits_on(prim: np.ndarray, actor_of: np.ndarray, actor: int) -> int:
    """How many of the rays (their primitive ids, −1 for a miss) hit a triangle of `actor`."""
    n = 0
    for p in prim:
        if p >= 0 and actor_of[p] == actor:
            n += 1
    return n


def fill_rays(world: np.ndarray, directions: np.ndarray, out: np.ndarray) -> None:
    """(N, 6) float32 rows of a sensor's rays into `out`: its centre (world[:3, 3]) and each
    sensor-frame direction rotated by world[:3, :3] as `rotate` does."""
    _fill_rays(directions, world[:3, :3].astype(np.float32), world[:3, 3].astype(np.float32), out)


@numba.njit(cache=True, nogil=True)
def _fill_rays(v, r, origin, out):
    for i in range(v.shape[0]):
        for k in range(3):
            out[i, k] = origin[k]
    _rotate(v, r, out[:, 3:])


@numba.njit(cache=True, nogil=True)
def _rotate(v, r, out):
    for i in range(v.shape[0]):
        for k in range(3):
            out[i, k] = (v[i, 0] * r[k, 0] + v[i, 1] * r[k, 1]) + v[i, 2] * r[k, 2]


def pose_matrix(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return mount(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), (x, y, z))


class FrameGeometry:
    """The static world plus every vehicle's mesh, re-posed each frame and cast against."""

    def __init__(self, static: Mesh, vehicles: list[Mesh]):
        # The static world in chunks of STATIC_CHUNK_M squares, so a view culls what lies outside
        # it (raster.py): its triangles reordered, each chunk with its own vertices.
        order, static_vertices, static_triangles, sv, st, static_spheres = raster.split_by_place(
            static.vertices, static.triangles, STATIC_CHUNK_M
        )
        self.static_vertices = static_vertices.astype(np.float32)
        self.local = np.concatenate([m.vertices for m in vehicles]).astype(np.float32)
        self.vertex_actor = np.concatenate(
            [np.full(len(m.vertices), i) for i, m in enumerate(vehicles)]
        )
        offsets = np.cumsum([len(static_vertices)] + [len(m.vertices) for m in vehicles[:-1]])
        self.triangles = np.concatenate(
            [static_triangles] + [m.triangles + o for m, o in zip(vehicles, offsets)]
        ).astype(np.uint32)
        self.triangles_i64 = self.triangles.astype(np.int64)  # the rasteriser's index type
        self.surface = np.concatenate([static.surface[order]] + [m.surface for m in vehicles])
        self.albedo = np.concatenate([static.albedo[order]] + [m.albedo for m in vehicles])
        self.actor = np.concatenate(
            [np.full(static.n_triangles, NO_ACTOR)]
            + [np.full(m.n_triangles, i) for i, m in enumerate(vehicles)]
        )
        # chunks for the rasteriser: the static world's, then each vehicle (its sphere, around its
        # bounding box in its own frame, moves with it)
        self.chunk_vertices = np.r_[sv, sv[-1] + np.cumsum([len(m.vertices) for m in vehicles])]
        self.chunk_triangles = np.r_[st, st[-1] + np.cumsum([m.n_triangles for m in vehicles])]
        self.static_spheres = static_spheres
        local = np.array([raster.bounding_sphere(m.vertices) for m in vehicles]).reshape(-1, 4)
        self.local_centres, self.radii = local[:, :3], local[:, 3]
        self.reflectivity = REFLECTIVITY[self.surface]
        self.emissive = EMISSIVE[self.surface]
        self._scene: o3d.t.geometry.RaycastingScene | None = None
        self.vertices: np.ndarray | None = None  # (V, 3) float32, posed by `place`
        self.face_normals: np.ndarray | None = None  # (T, 3) float32, posed by `place`
        self.chunks: raster.Chunks | None = None  # posed by `place`

    def place(
        self, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, z: np.ndarray | None = None
    ) -> None:
        """Pose every mesh: yaw about +z, then (x, y, z); z is 0 for ground vehicles (the UAV
        flies)."""
        z = np.zeros(len(x)) if z is None else np.asarray(z, np.float64)
        n_static = len(self.static_vertices)
        vertices = np.empty((n_static + len(self.local), 3), np.float32)
        vertices[:n_static] = self.static_vertices
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        cy, sy = np.cos(yaw), np.sin(yaw)
        _pose(self.local, self.vertex_actor, x, y, cy, sy, z, vertices[n_static:])
        self.vertices = vertices
        self.face_normals = face_normals(vertices, self.triangles_i64)
        lc, n_chunks = self.local_centres, len(self.static_spheres)
        spheres = np.empty((n_chunks + len(lc), 4))
        spheres[:n_chunks] = self.static_spheres
        spheres[n_chunks:, 0] = cy * lc[:, 0] - sy * lc[:, 1] + x
        spheres[n_chunks:, 1] = sy * lc[:, 0] + cy * lc[:, 1] + y
        spheres[n_chunks:, 2] = lc[:, 2] + z
        spheres[n_chunks:, 3] = self.radii
        self.chunks = raster.Chunks(self.chunk_vertices, self.chunk_triangles, spheres)
        self._scene = None  # built on first use by `cast` or `occluded`

    @property
    def scene(self) -> o3d.t.geometry.RaycastingScene:
        """Open3D's ray caster over the posed meshes, for rays from anywhere to anywhere. The
        generator's own rays do not need it (`cast_from`, `occluded_parallel`); it answers the
        general queries and is what those are checked against."""
        if self._scene is None:
            scene = o3d.t.geometry.RaycastingScene(nthreads=1)
            scene.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.triangles))
            self._scene = scene
        return self._scene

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

    def cast_from(
        self, world: np.ndarray, grids: list[raster.RayGrid], dirs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(t_hit, primitive id) per ray of a sensor at pose `world` (sensor frame to world) whose
        rays, all from its centre, are laid out by `grids` and point along `dirs` (world frame):
        the hits a cast of those rays gives, found by rasterising (`raster.py`)."""
        return raster.cast(
            self.vertices,
            self.triangles_i64,
            self.chunks,
            world[:3, 3].astype(np.float32),
            world[:3, :3],
            grids,
            dirs,
        )

    def occluded(self, origins: np.ndarray, directions: np.ndarray, max_dist: float) -> np.ndarray:
        """Whether anything lies within max_dist along each (unit) ray: shadow rays."""
        return self.occluded_rays(ray_buffer(origins, directions), max_dist)

    def occluded_rays(self, rays: np.ndarray, max_dist: float) -> np.ndarray:
        """`occluded` for rays packed as (N, 6) float32 origin, direction rows."""
        out = self.scene.test_occlusions(
            o3d.core.Tensor(rays), tnear=0.0, tfar=max_dist, nthreads=1
        )
        return out.numpy().astype(bool)

    def occluded_parallel(self, rays: np.ndarray, max_dist: float) -> np.ndarray:
        """`occluded_rays` for rays that share one direction, such as shadow rays toward the
        sun, answered by binning them (`shadow_rays.py`)."""
        return shadow_rays.occluded(self.vertices, self.triangles_i64, rays, max_dist)


@numba.njit(cache=True, nogil=True)
def _pose(local, actor, x, y, cos_yaw, sin_yaw, z, out):
    """Each vehicle vertex in the world: its actor's yaw about +z, then (x, y, z), in float64
    and rounded to float32 once."""
    for i in range(local.shape[0]):
        a = actor[i]
        lx, ly = np.float64(local[i, 0]), np.float64(local[i, 1])
        out[i, 0] = cos_yaw[a] * lx - sin_yaw[a] * ly + x[a]
        out[i, 1] = sin_yaw[a] * lx + cos_yaw[a] * ly + y[a]
        out[i, 2] = np.float64(local[i, 2]) + z[a]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def face_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(T, 3) float32 unit normal of each triangle, (v1 − v0) × (v2 − v0): the geometric normal a
    ray caster reports, up to its sign, which every user turns toward the viewer."""
    out = np.empty((triangles.shape[0], 3), np.float32)
    for f in range(triangles.shape[0]):
        a, b, c = triangles[f, 0], triangles[f, 1], triangles[f, 2]
        e1 = np.empty(3)
        e2 = np.empty(3)
        for k in range(3):
            e1[k] = float(vertices[b, k]) - float(vertices[a, k])
            e2[k] = float(vertices[c, k]) - float(vertices[a, k])
        nx = e1[1] * e2[2] - e1[2] * e2[1]
        ny = e1[2] * e2[0] - e1[0] * e2[2]
        nz = e1[0] * e2[1] - e1[1] * e2[0]
        length = math.sqrt(nx * nx + ny * ny + nz * nz)
        if length == 0.0:
            length = 1.0  # a degenerate triangle: no ray hits it
        out[f, 0], out[f, 1], out[f, 2] = nx / length, ny / length, nz / length
    return out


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
    world_dirs: np.ndarray,
    geometry: FrameGeometry,
    self_actor: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) float32 x, y, z, intensity in the sensor frame, and the actor of each return.

    Intensity: reflectivity of the material × Lambert cosine of the incidence angle, with noise;
    returns on the agent's own body are removed as real drivers' self-filters do.
    """
    kept = _kept_returns(
        prim, t, geometry.actor, self_actor, spec.max_range_m, rng.random(len(t)), spec.dropout
    )
    range_noise = rng.normal(0.0, spec.range_noise_m, len(kept))
    intensity_noise = rng.normal(0.0, spec.intensity_noise, len(kept))
    points = np.empty((len(kept), 4), np.float32)
    actor = np.empty(len(kept), np.int64)
    _returns(
        kept,
        prim,
        t,
        dirs_sensor,
        world_dirs,
        geometry.face_normals,
        geometry.reflectivity,
        geometry.actor,
        range_noise,
        intensity_noise,
        points,
        actor,
    )
    return points, actor


@numba.njit(cache=True, nogil=True)
def _kept_returns(prim, t, actor_of, self_actor, max_range, draw, dropout):
    """The rays that make a return: a hit within range, not on the agent's own body, and not
    dropped (its uniform draw at least `dropout`)."""
    kept = np.empty(len(prim), np.int64)
    n = 0
    for i in range(len(prim)):
        p = prim[i]
        if p >= 0 and t[i] <= max_range and actor_of[p] != self_actor and draw[i] >= dropout:
            kept[n] = i
            n += 1
    return kept[:n]


@numba.njit(cache=True, nogil=True)
def _returns(
    kept,
    prim,
    t,
    dirs_sensor,
    world_dirs,
    normals,
    reflectivity,
    actor_of,
    range_noise,
    intensity_noise,
    points,
    actor,
):
    """Each kept ray's point (its sensor-frame direction × the noisy range, float64 rounded to
    float32 once) and intensity (reflectivity × (0.3 + 0.7 |cos incidence|) in float32, + noise,
    clipped to [0, 1]), and the actor it hit."""
    f3, f7 = np.float32(0.3), np.float32(0.7)
    for k in range(len(kept)):
        i, p = kept[k], prim[kept[k]]
        r = np.float64(t[i]) + range_noise[k]
        for c in range(3):
            points[k, c] = dirs_sensor[i, c] * r
        cos_inc = abs(
            normals[p, 0] * world_dirs[i, 0]
            + normals[p, 1] * world_dirs[i, 1]
            + normals[p, 2] * world_dirs[i, 2]
        )
        inten = reflectivity[p] * (f3 + f7 * cos_inc) + intensity_noise[k]
        points[k, 3] = min(max(inten, 0.0), 1.0)
        actor[k] = actor_of[p]
