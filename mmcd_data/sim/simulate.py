"""One trial: build the scene, then per frame sense (all agents), decide (a policy, the expert by
default: `policies.py`), move (traffic; the loop's core is `drive.py`).

Frame i is observed at t = START_NS + i/rate (`drive.frame_t_ns`); its action is the policy's
decision on that observation, and the world then advances by one period with the ego driving by
that decision.

Recorded per frame: action = {brake, brake_raw, throttle, steer, speed, ttc_s (first predicted
overlap within the look-ahead, or None), cause (actor index that made it brake, or None)};
hazard = {actor, agents: {agent: {lidar_returns, pixels}}} where actor is the cause while
braking and otherwise the scenario's threat (None in normal trials), and the counts are the
returns and pixels that hit that actor's triangles (an agent's own body never counts).
Actor indices are stable within a trial (0 is the ego). actors = every actor's ground-truth box
and velocity in the world frame (`ground_truth.py`, schema.TOPIC_ACTORS).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

import mmcd_data
from mmcd_data import schema
from mmcd_data.io.text_seed import CRC32, seed_from_text
from mmcd_data.sim import ground_truth, memory, raster, sensors
from mmcd_data.sim.drive import Drive, Observation, frame_t_ns
from mmcd_data.sim.expert import Action
from mmcd_data.sim.meshes import vehicle_mesh
from mmcd_data.sim.policies import Expert, Policy, recorded_action
from mmcd_data.sim.scenarios import Scene, build_scene
from mmcd_data.sim.sensors import CameraSpec, FrameGeometry, LidarSpec
from mmcd_data.sim.shading import Noise, encode_jpeg, shade_rays
from mmcd_data.sim.uav import uav_mesh
from mmcd_data.trial import AgentFrame, Frame, Trial, TrialInfo

SOURCE = "mmcd-sim"


@dataclass(frozen=True)
class TrialSpec:
    scenario: str
    index: int
    seed: int
    accident: bool
    frames: int
    rate_hz: float
    n_background: int
    lidar: LidarSpec
    camera: CameraSpec
    comm_range_m: float = schema.DEFAULT_COMM_RANGE_M
    depth: bool = False  # record each camera's depth image too (docs/generator.md §4)


def trial_rng(seed: int, scenario: str, index: int) -> np.random.Generator:
    """Independent of worker count and order: a function of (seed, scenario, index) only."""
    return np.random.default_rng(
        np.random.SeedSequence([seed, seed_from_text(scenario, digest=CRC32), index])
    )


@dataclass
class _Rig:
    name: str
    actor: int  # index of its mesh in the frame geometry (the UAV's follows the vehicles')
    lidar_mount: np.ndarray
    camera_mount: np.ndarray


def _rigs(scene: Scene) -> list[_Rig]:
    rigs = [_Rig(schema.EGO, scene.ego, *_vehicle_mounts(scene, scene.ego))]
    rigs += [_Rig(name, i, *_vehicle_mounts(scene, i)) for name, i in scene.collaborators.items()]
    if scene.hover is not None:
        h = scene.hover
        rigs.append(
            _Rig(
                schema.AERIAL_COLLABORATORS[0],
                len(scene.actors),
                sensors.aerial_lidar_mount(h.pitch_deg),
                sensors.aerial_camera_mount(h.pitch_deg),
            )
        )
    return rigs


def camera_of(spec: TrialSpec, rig: _Rig) -> CameraSpec:
    """The UAV's camera has the vehicles' image size and a narrower field of view."""
    if rig.name in schema.AERIAL_COLLABORATORS:
        return replace(spec.camera, hfov_deg=sensors.AERIAL_HFOV_DEG)
    return spec.camera


def _vehicle_mounts(scene: Scene, i: int) -> tuple[np.ndarray, np.ndarray]:
    shape = scene.actors[i].shape
    return sensors.vehicle_lidar_mount(shape), sensors.vehicle_camera_mount(shape)


class _Clock:
    """Accumulates seconds per stage, for the benchmark's time split."""

    def __init__(self, sink: dict[str, float] | None):
        self.sink, self.t = sink, time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        if self.sink is not None:
            self.sink[stage] = self.sink.get(stage, 0.0) + now - self.t
        self.t = now


def trial_scene(spec: TrialSpec) -> tuple[Scene, np.random.Generator]:
    """The trial's scene and the generator of its sensor noise, drawn as every trial draws them."""
    rng = trial_rng(spec.seed, spec.scenario, spec.index)
    scene_rng, noise_rng = rng.spawn(2)
    scene = build_scene(
        spec.scenario, scene_rng, spec.accident, spec.n_background, 1.0 / spec.rate_hz
    )
    return scene, noise_rng


def sensing_rig(
    spec: TrialSpec,
    scene: Scene,
    rng: np.random.Generator,
    timings: dict[str, float] | None = None,
) -> SensingRig:
    """Everything sensing needs for the whole trial, built once (`rng`: the sensor noise)."""
    meshes = [vehicle_mesh(a.shape, a.paint, a.cargo) for a in scene.actors]
    meshes += [uav_mesh()] if scene.hover is not None else []
    rigs = _rigs(scene)
    intrinsics = {r.name: camera_of(spec, r).intrinsics() for r in rigs}
    return SensingRig(
        spec,
        scene,
        FrameGeometry(scene.layout.mesh, meshes),
        rigs,
        spec.lidar.directions(),
        {r.name: camera_of(spec, r).directions() for r in rigs},
        raster.lidar_grids(*spec.lidar.angles()),
        {name: [raster.camera_grid(k)] for name, k in intrinsics.items()},
        rng,
        _Clock(timings),
        intrinsics,
        [ground_truth.local_box(m) for m in meshes],
    )


def simulate(
    spec: TrialSpec, timings: dict[str, float] | None = None, policy: Policy | None = None
) -> Trial:
    """The trial of `spec`, its ego braking by `policy` (the expert by default), frame by frame:
    sense (every agent's sensors), decide (the policy), move (the traffic, `drive.py`)."""
    memory.keep_freed_memory()  # the frame loop frees and reallocates the same arrays
    scene, noise_rng = trial_scene(spec)
    rig = sensing_rig(spec, scene, noise_rng, timings)
    drive = Drive(scene, spec.rate_hz)
    policy = Expert() if policy is None else policy
    policy.reset()
    frames = []
    for _ in range(spec.frames):
        seen = drive.observe()
        rig.clock.lap("expert")
        sight, extra = sense_frame(rig, seen)
        brake = policy.decide(sensed(rig, seen, sight, extra) if policy.needs_sensors else seen)
        frames.append(recorded_frame(rig, seen, sight, extra, recorded_action(policy, seen, brake)))
        drive.move(brake)
        rig.clock.lap("expert")
    return trial_of(rig, frames)


def sense_frame(rig: SensingRig, seen: Observation) -> tuple[Sight, list]:
    """Frame `seen` through every agent's sensors, and the UAV's ground-truth entry (if any)."""
    placed, speeds, extra = with_uav(rig.scene, seen.poses, seen.state.v, rig.boxes, seen.t_s)
    return sense(rig, placed, speeds), extra


def sensed(rig: SensingRig, seen: Observation, sight: Sight, extra: list) -> Observation:
    """Frame `seen` as a policy that reads the sensors gets it: every present agent's view, and
    the trial they belong to without its frames (`trial_of`), so that a model can build the sample
    a recording of this frame would be (`Observation.live_trial`); and the actors' ground-truth
    boxes a recording of it lists (`recorded_frame`'s, without the decision's hazard)."""
    actors = ground_truth.actors_message(
        rig.scene, seen.traffic, seen.state, rig.boxes, None, extra
    )["actors"]
    return replace(seen, agents=sight.agents, trial=trial_of(rig, []), actors=tuple(actors))


def recorded_frame(
    rig: SensingRig, seen: Observation, sight: Sight, extra: list, act: Action
) -> Frame:
    """What a recording holds of frame `seen`: the sensors' views, the action, the hazard's hit
    counts (the hazard: the cause while braking, else the scenario's threat) and the actors."""
    scene, i = rig.scene, seen.frame
    hazard = act.cause if act.brake else scene.threat
    actors = ground_truth.actors_message(scene, seen.traffic, seen.state, rig.boxes, hazard, extra)
    return Frame(
        i,
        frame_t_ns(i, rig.spec.rate_hz),
        sight.agents,
        act.as_dict(),
        {"actor": hazard, "agents": sight.counts(hazard)},
        actors,
    )


def trial_of(rig: SensingRig, frames: list[Frame], origin: str | None = None) -> Trial:
    """The recorded frames of `rig`'s trial as a `Trial`; `origin` names what made it (the
    generator and its version by default)."""
    spec = rig.spec
    info = TrialInfo(
        spec.scenario,
        schema.trial_id(spec.scenario, spec.index),
        spec.seed,
        SOURCE,
        f"{SOURCE} {mmcd_data.__version__}" if origin is None else origin,
        spec.rate_hz,
        spec.comm_range_m,
    )
    return Trial(
        info,
        frames,
        rig.intrinsics,
        {r.name: r.lidar_mount for r in rig.rigs},
        {r.name: r.camera_mount for r in rig.rigs},
    )


def with_uav(scene: Scene, xyyaw, v: np.ndarray, boxes, t: float):
    """Every mesh's (x, y, yaw, z) and speed at time t, the UAV's appended after the vehicles', and
    the UAV's ground-truth entry (none in ground scenarios)."""
    x, y, yaw = xyyaw
    z = np.zeros(len(x))
    if scene.hover is None:
        return (x, y, yaw, z), v, []
    (hx, hy, hz, hyaw), rate = scene.hover.state(t)
    i = len(x)
    entry = ground_truth.entry(i, "uav", boxes[i], hx, hy, hz, hyaw, rate[:3])
    return (
        (np.append(x, hx), np.append(y, hy), np.append(yaw, hyaw), np.append(z, hz)),
        np.append(v, np.linalg.norm(rate[:3])),
        [entry],
    )


@dataclass(frozen=True)
class SensingRig:
    """What sensing needs that stays fixed for a whole trial: the scene and its geometry, every
    agent's rig, the sensors' ray directions, the noise generator and the stage clock."""

    spec: TrialSpec
    scene: Scene
    geometry: FrameGeometry
    rigs: list[_Rig]
    lidar_dirs: np.ndarray
    cam_dirs: dict[str, np.ndarray]
    lidar_grids: list[raster.RayGrid]
    cam_grids: dict[str, list[raster.RayGrid]]
    rng: np.random.Generator
    clock: _Clock
    intrinsics: dict[str, np.ndarray]  # every agent's camera matrix
    boxes: list[ground_truth.LocalBox]  # every mesh's ground-truth box, the UAV's last

    @property
    def rays_per_agent(self) -> tuple[int, int]:
        """(LiDAR rays, camera rays) of one agent: its LiDAR's rays, and its pixels."""
        return len(self.lidar_dirs), self.spec.camera.width * self.spec.camera.height


@dataclass(frozen=True)
class _Cast:
    """One frame's rays of one kind for all present agents, agent after agent: per ray its
    (origin, direction) row, distance and primitive (the face's normal is the geometry's)."""

    rays: np.ndarray  # (N, 6) float32
    t: np.ndarray
    prim: np.ndarray

    @property
    def dirs(self) -> np.ndarray:
        return self.rays[:, 3:]


@dataclass(frozen=True)
class Sight:
    """One frame's sensor views: every present agent's `AgentFrame` (what a recording holds and
    a policy that needs sensors sees), and what each agent's LiDAR returns and camera pixels hit,
    for the hazard's hit counts once the hazard is known (it depends on the decision)."""

    agents: dict[str, AgentFrame]
    lidar_actor: dict[str, np.ndarray]  # per agent, the actor each LiDAR return hit
    camera_prim: dict[str, np.ndarray]  # per agent, the primitive each pixel hit (−1: none)
    own: dict[str, int]  # per agent, its own actor index (its body never counts)
    actor_of: np.ndarray  # per primitive, its actor

    def counts(self, hazard: int | None) -> dict[str, dict[str, int]]:
        """Per agent, the LiDAR returns and camera pixels on the hazard actor."""
        return {
            name: {
                "lidar_returns": _hits(self.lidar_actor[name], hazard),
                "pixels": 0
                if hazard is None or hazard == self.own[name]
                else sensors.hits_on(self.camera_prim[name], self.actor_of, hazard),
            }
            for name in self.agents
        }


def sense(rig: SensingRig, placed, speeds: np.ndarray) -> Sight:
    """Every present agent's LiDAR and camera hits; every camera's image shaded, toned and given
    noise at once; then per agent its LiDAR returns and its JPEG (the noise drawn in that order)."""
    poses, present = _place(rig, placed)
    lidar, cams = _cast(rig, poses, present)
    images = _shade_cameras(rig, cams)
    agents, lidar_actor, camera_prim = {}, {}, {}
    n = rig.rays_per_agent[1]
    for k, r in enumerate(present):
        points, lidar_actor[r.name] = _lidar(rig, lidar, k, r)
        agents[r.name] = AgentFrame(
            poses[r.name],
            round(float(speeds[r.actor]), 6),
            _camera(rig, images, k),
            points,
            _depth(rig, cams, k, r) if rig.spec.depth else None,
        )
        camera_prim[r.name] = cams.prim[k * n : (k + 1) * n]
    own = {r.name: r.actor for r in present}
    return Sight(agents, lidar_actor, camera_prim, own, rig.geometry.actor)


def _place(rig: SensingRig, placed) -> tuple[dict[str, np.ndarray], list[_Rig]]:
    """Move the meshes to this frame's poses; every rig's pose, and the rigs within comm range."""
    x, y, yaw, z = placed
    rig.geometry.place(x, y, yaw, z)
    poses = {
        r.name: sensors.pose_matrix(x[r.actor], y[r.actor], yaw[r.actor], z[r.actor])
        for r in rig.rigs
    }
    ego_xyz = poses[schema.EGO][:3, 3]
    present = [
        r
        for r in rig.rigs
        if np.linalg.norm(poses[r.name][:3, 3] - ego_xyz) <= rig.spec.comm_range_m
    ]
    return poses, present


def _rays(blocks: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """The (N, 6) float32 buffer of every (sensor pose, sensor-frame directions) block in turn,
    the directions rotated straight into it."""
    rays = np.empty((sum(len(d) for _, d in blocks), 6), np.float32)
    start = 0
    for world, d in blocks:
        sensors.fill_rays(world, d, rays[start : start + len(d)])
        start += len(d)
    return rays


def _cast(
    rig: SensingRig, poses: dict[str, np.ndarray], present: list[_Rig]
) -> tuple[_Cast, _Cast]:
    """Every present agent's LiDAR and camera rays, and their hits, found by rasterising the
    frame from each sensor's centre (`raster.py`): the hits a ray cast of the same rays gives."""
    lidar_worlds = [poses[r.name] @ r.lidar_mount for r in present]
    cam_worlds = [poses[r.name] @ r.camera_mount for r in present]
    lidar_rays = _rays([(w, rig.lidar_dirs) for w in lidar_worlds])
    cam_rays = _rays([(w, rig.cam_dirs[r.name]) for w, r in zip(cam_worlds, present)])
    rig.clock.lap("setup")
    lidar = _hits_of(rig, lidar_rays, lidar_worlds, [rig.lidar_grids] * len(present))
    cams = _hits_of(rig, cam_rays, cam_worlds, [rig.cam_grids[r.name] for r in present])
    rig.clock.lap("raycast")
    return lidar, cams


def _hits_of(rig: SensingRig, rays: np.ndarray, worlds, grids) -> _Cast:
    """The hits of each sensor's block of `rays` (equal blocks, sensor after sensor)."""
    t = np.empty(len(rays), np.float32)
    prim = np.empty(len(rays), np.int64)
    n = len(rays) // max(len(worlds), 1)
    for k, (world, g) in enumerate(zip(worlds, grids)):
        block = slice(k * n, (k + 1) * n)
        t[block], prim[block] = rig.geometry.cast_from(world, g, rays[block, 3:])
    return _Cast(rays, t, prim)


def _shade_cameras(rig: SensingRig, cams: _Cast) -> np.ndarray:
    """Every camera's 8-bit BGR image of the frame, (N, 3) rows agent after agent: shaded, toned
    and given sensor noise (drawn here, for all cameras at once) in one call."""
    noise = Noise.draw(len(cams.prim), rig.spec.camera.pixel_noise, rig.rng)
    images = shade_rays(rig.geometry, cams.rays, cams.t, cams.prim, rig.scene.lighting, noise)
    rig.clock.lap("shading")
    return images


def _lidar(rig: SensingRig, lidar: _Cast, k: int, r: _Rig) -> tuple[np.ndarray, np.ndarray]:
    """Agent k's LiDAR points and the actor each return hit."""
    n_l = rig.rays_per_agent[0]
    sl = slice(k * n_l, (k + 1) * n_l)
    out = sensors.lidar_points(
        rig.spec.lidar,
        rig.lidar_dirs,
        lidar.t[sl],
        lidar.prim[sl],
        lidar.dirs[sl],
        rig.geometry,
        r.actor,
        rig.rng,
    )
    rig.clock.lap("lidar")
    return out


def _camera(rig: SensingRig, images: np.ndarray, k: int) -> bytes:
    """Agent k's JPEG."""
    cam_spec = rig.spec.camera
    n = cam_spec.width * cam_spec.height
    jpeg = encode_jpeg(
        images[k * n : (k + 1) * n].reshape(cam_spec.height, cam_spec.width, 3),
        cam_spec.jpeg_quality,
    )
    rig.clock.lap("encode")
    return jpeg


def _depth(rig: SensingRig, cams: _Cast, k: int, r: _Rig) -> np.ndarray:
    """Agent k's depth image from the distances its camera rays already hit (no extra cast)."""
    n = rig.spec.camera.width * rig.spec.camera.height
    return sensors.depth_image(rig.spec.camera, rig.cam_dirs[r.name], cams.t[k * n : (k + 1) * n])


def _hits(actor_of_each: np.ndarray, hazard: int | None) -> int:
    """How many returns or pixels landed on the hazard actor (0 when there is none)."""
    return int(np.sum(actor_of_each == hazard)) if hazard is not None else 0
