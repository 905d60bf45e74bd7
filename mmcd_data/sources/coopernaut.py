"""COOPERNAUT / AutoCast episode folders → `Recording` (docs/data-contract.md §2.3).

Layout (AutoCastSim AVR/DataLogger.py, read by COOPERNAUT utils/point_transformer_loader.py):
`AutoCast_{6,8,10}/{Train,Val}/<trace>/episode_<n>/` holding
- `measurements/<frame:05d>.json`, one per recorded CARLA frame, of which we read
  `ego_vehicle_id`; `ego_vehicle_transform` {x, y, z, roll, pitch, yaw} (CARLA: metres, degrees,
  left-handed); `brake` (continuous, 0…1), `throttle`, `steer`; `ego_vehicle_can_speed` (m/s);
  `other_actors` {actor id: {`type` (the CARLA blueprint id, `vehicle.audi.tt`), `transform`
  (as the ego's), `velocity` (planar speed, m/s), `velocity_vec` {vx, vy, vz} (m/s, CARLA world
  frame), `bounding_box` {loc_x, loc_y, loc_z, extent_x, extent_y, extent_z} (CARLA's
  `actor.bounding_box`: the box centre in the actor's frame and its half sizes, metres; recorded
  for vehicles and walkers only)}}: every actor of scenario runner's actor pool alive at the
  frame, the ego too (DataLogger.compile_other_actors_state);
- `<actorid>_LIDAR/<frame:05d>.npy`: float32 (N, 3) x, y, z in the LiDAR's CARLA frame with z
  negated (AVR Utils.lidar_obj_2_xyz_numpy; COOPERNAUT negates it back on loading);
- `<egoid>_RGB/<frame:05d>.png`: the ego's RGB camera (AutoCast's human_agent: 720×720, fov 90°,
  50 m above the car, pitched −90°: a bird's-eye view).

Conversion: z negated back, then left → right-handed (y negated, sources/handedness.py); poses from
the CARLA transforms, likewise converted. The LiDAR mount follows AutoCast's sensor spec: on the
roof, `2·extent_z + LidarRoofTopDistance (0.5 m)` above the actor origin (COOPERNAUT's z
compensation), yawed by `LidarYawCorrection` (90° in CARLA, −90° once right-handed). The files
carry no intensity: it is recorded as 0 (the dataset card says so). Time: AutoCast steps CARLA
synchronously at `Utils.CarlaFPS` = 20 Hz and names files by frame number, so
t = frame / 20 Hz. Scenario from the `AutoCast_N` folder: 6 overtaking, 8 left_turn,
10 red_light (COOPERNAUT README, "Scene number").

Ground truth (schema.TOPIC_ACTORS): one message per measurements file, `hazard` null (AutoCast
does not say which actor makes the ego brake), `actors` every vehicle of `other_actors` (type
`vehicle.*`, or no type; walkers, props and traffic lights are left out: the contract's classes
are vehicles) sorted by id: centre = the actor's transform applied to the box's `loc_*` (or, with
no `loc_*`, to (0, 0, extent_z): the box standing on the actor's origin), size = 2 × extents,
yaw = the right-handed heading of the converted transform, velocity = `velocity_vec` with y
negated (or, with none, the planar `velocity` along the heading); class from the blueprint
(`BLUEPRINT_CLASSES`, else "car"). The ground truth is optional (validate.leave_out): a vehicle
without a well-formed box leaves out the episode's ground truth, every frame's (a trial's boxes are
whole or absent), with a note naming the file and `other_actors.<id>.bounding_box.<field>`; the
episode is kept. The box's `extent_z` of an agent's own vehicle also places its LiDAR (below), so
there it is required. Actors that scenario runner spawns outside its pool (scenario 10's row of
parked trucks) are not in `other_actors`, so not in the ground truth.

Every file is read through the path rule of sources/paths.py (nothing outside the source root,
no FIFO) and every number through the shared validator (mmcd_data/recording/validate.py) as it is
read, so a reason names the file of the frame at fault: `…/260_LIDAR/00104.npy: truncated .npy …`.
"""

from __future__ import annotations

import io
import json
import re
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from mmcd_data import schema
from mmcd_data.errors import DataError
from mmcd_data.recording.validate import (
    MAX_SPEED_MS,
    check_action,
    check_points,
    check_pose,
    check_scalar,
    decode_image,
    leave_out,
)
from mmcd_data.sources import handedness
from mmcd_data.sources.jpeg import encode_jpeg
from mmcd_data.sources.naming import UNKNOWN_SCENARIO, measured_rate_hz, trial_id_for
from mmcd_data.sources.options import SourceItem, SourceOptions
from mmcd_data.sources.paths import folder_inside, read_bytes
from mmcd_data.trial import CameraIntrinsics, Recording, Stamped, TrialInfo

AUTOCAST_SCENARIOS = {6: "overtaking", 8: "left_turn", 10: "red_light"}
AUTOCAST_DIR_RE = re.compile(r"^AutoCast_(\d+)")
SENSOR_DIR_RE = re.compile(r"^(\d+)_(LIDAR|RGB)$")  # an actor's sensor folder
CARLA_FPS = 20.0
LIDAR_ROOF_TOP_M = 0.5
LIDAR_YAW_CORRECTION_DEG = 90.0
CAMERA_HEIGHT_M = 50.0  # Utils.LidarRange: the BEV camera sits this far above the car
CAMERA_FOV_DEG = 90.0
MEASUREMENTS = "measurements"
NPY_MAGIC = b"\x93NUMPY"
_OPTICAL_TO_BODY = np.array(
    [[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=np.float64
)
# AutoCast's `type` (CARLA blueprint id) → schema.ACTOR_CLASSES; any other `vehicle.*` is a "car"
# (two-wheelers too: the classes have none). The carlacola is AutoCast's occluding truck.
VEHICLE_BLUEPRINT = "vehicle."
BLUEPRINT_CLASSES = {
    "vehicle.carlamotors.carlacola": "truck",
    "vehicle.carlamotors.european_hgv": "truck",
    "vehicle.carlamotors.firetruck": "truck",
    "vehicle.mitsubishi.fusorosa": "truck",  # a bus: the nearest class
    "vehicle.ford.ambulance": "van",
    "vehicle.mercedes.sprinter": "van",
    "vehicle.volkswagen.t2": "van",
    "vehicle.volkswagen.t2_2021": "van",
}
# A box's half size (and its centre's offset from the actor) in metres: above 50 m it is a unit
# mix-up (centimetres), below 1 cm not a vehicle's box.
MIN_EXTENT_M, MAX_EXTENT_M = 0.01, 50.0
# boxes rounded to 0.1 mm (0.1 mrad, 0.1 mm/s), as the generator's are (sim/ground_truth.py)
BOX_DIGITS = 4
ACTORS_KIND = "objects_left_out"  # the note kind, as a ROS 2 bag's invalid objects topic makes


def is_episode(path: Path) -> bool:
    """Looks like an episode (usable or not): a measurements/ folder or an actor's sensor folder.
    Only names and stat: nothing is listed or opened outside the folder."""
    if (path / MEASUREMENTS).is_dir():
        return True
    return path.is_dir() and any(SENSOR_DIR_RE.match(d.name) and d.is_dir() for d in path.iterdir())


def scenario_of(path: Path, options: SourceOptions) -> tuple[str, list[str]]:
    """(scenario, id parts after the AutoCast_N folder) for an episode folder."""
    parts = path.resolve().parts
    for i in range(len(parts) - 1, -1, -1):
        m = AUTOCAST_DIR_RE.match(parts[i])
        if m and int(m.group(1)) in AUTOCAST_SCENARIOS:
            return options.scenario or AUTOCAST_SCENARIOS[int(m.group(1))], list(parts[i + 1 :])
    return options.scenario or UNKNOWN_SCENARIO, list(parts[-2:])


def _npy_header(path: Path, data: bytes) -> tuple[tuple[int, ...], np.dtype, int]:
    """(shape, dtype, header bytes) of a .npy, with the real cause when it is not one."""
    if data[:1] == b"\x80":  # pickle protocol ≥ 2 opcode PROTO
        raise DataError(path, "a Python pickle, not a .npy array: refused to unpickle")
    if not data.startswith(NPY_MAGIC):
        raise DataError(path, f"not a .npy array: no NumPy header (starts with {data[:12]!r})")
    f = io.BytesIO(data)
    try:
        major, _ = np.lib.format.read_magic(f)
        read = (
            np.lib.format.read_array_header_1_0
            if major == 1
            else np.lib.format.read_array_header_2_0
        )
        shape, _, dtype = read(f)
    except ValueError as e:
        raise DataError(path, f"not a .npy array: bad header ({e})") from None
    return shape, dtype, f.tell()


def load_npy(path: Path, root: str | Path) -> np.ndarray:
    """A LiDAR .npy: plain numeric (N, 3|4) float array, never unpickled; the reason names the
    real cause (empty, truncated, not an array, pickled, wrong shape, wrong dtype)."""
    data = read_bytes(path, root)
    shape, dtype, start = _npy_header(path, data)
    if dtype.hasobject:
        raise DataError(
            path, "holds Python objects (dtype object, stored pickled): refused to unpickle"
        )
    expected, held = int(np.prod(shape)) * dtype.itemsize, len(data) - start
    if held < expected:
        raise DataError(
            path,
            f"truncated .npy: its header says {shape} {dtype} ({expected} bytes), "
            f"the file holds {held}",
        )
    if len(shape) != 2 or shape[1] not in (3, 4):
        raise DataError(path, f"wrong shape {shape}: expected (N, 3) or (N, 4) points")
    if dtype.kind != "f":
        raise DataError(path, f"wrong dtype {dtype}: expected float32 or float64 points")
    return np.load(io.BytesIO(data), allow_pickle=False)


def lidar_points(path: Path, root: str | Path) -> np.ndarray:
    """AutoCast .npy → (N, 4) float32 x, y, z, intensity in our right-handed LiDAR frame."""
    arr = load_npy(path, root)
    pts = np.zeros((len(arr), 4), dtype=schema.LIDAR_DTYPE)
    pts[:, :3] = arr[:, :3]
    if arr.shape[1] == 4:
        pts[:, 3] = arr[:, 3]
    check_points(str(path), "points", pts)  # float64 beyond float32's range is infinite here
    pts[:, 2] = -pts[:, 2]  # undo AutoCast's stored z negation
    return handedness.points_to_right_handed(pts)


def png_to_jpeg(path: Path, root: str | Path, size: tuple[int, int] | None) -> bytes:
    """A PNG → JPEG; `size` (w, h): what the episode's first image was (the calibration)."""
    img, noise = decode_image(read_bytes(path, root))
    if img is None:
        raise DataError(path, f"not a readable PNG image ({noise or 'OpenCV cannot decode it'})")
    if size is not None and (img.shape[1], img.shape[0]) != size:
        raise DataError(
            path,
            f"image is {img.shape[1]}x{img.shape[0]}, the episode's first is {size[0]}x{size[1]}",
        )
    return encode_jpeg(img)


def _read_json(path: Path, root: str | Path) -> dict:
    try:
        m = json.loads(read_bytes(path, root))
    except (UnicodeDecodeError, ValueError) as e:
        raise DataError(path, f"not a readable measurements JSON ({e})") from None
    if not isinstance(m, dict):
        raise DataError(path, f"measurements JSON is a {type(m).__name__}, not an object")
    return m


def _sensor_dirs(episode: Path, sensor: str, root: str | Path) -> dict[str, Path]:
    """actor id → its `<id>_<sensor>` folder (each checked against the source root)."""
    dirs = {}
    for d in sorted(episode.iterdir()):
        m = SENSOR_DIR_RE.match(d.name)
        if m and m.group(2) == sensor and d.is_dir():
            folder_inside(d, root)
            dirs[m.group(1)] = d
    return dirs


def _transform_pose(path: Path, where: str, transform: dict) -> np.ndarray:
    values = {
        k: check_scalar(
            str(path), f"{where} {k}", transform.get(k, 0.0 if k in ("roll", "pitch") else None)
        )
        for k in ("x", "y", "z", "roll", "pitch", "yaw")
    }
    pose = handedness.carla_transform_to_pose(*values.values())
    check_pose(str(path), where, pose)
    return pose


def _kind(value: object) -> str:
    return "null" if value is None else f"a {type(value).__name__}"


def _object(path: Path, where: str, parent: dict, key: str) -> dict:
    """`parent[key]`, which must be a JSON object."""
    if key not in parent:
        raise DataError(path, f"{where}.{key}: missing")
    value = parent[key]
    if not isinstance(value, dict):
        raise DataError(path, f"{where}.{key}: is {_kind(value)}, not an object")
    return value


def _number(path: Path, where: str, parent: dict, key: str, lo: float, hi: float) -> float:
    """`parent[key]`, a finite number in [lo, hi] (validate.check_scalar)."""
    if key not in parent:
        raise DataError(path, f"{where}.{key}: missing")
    return check_scalar(str(path), f"{where}.{key}", parent[key], lo, hi)


def actor_class(path: Path, actor_id: str, actor: dict) -> str | None:
    """The schema.ACTOR_CLASSES entry of an `other_actors` entry; None for one that is not a
    vehicle (a walker, a prop, a traffic light). Without a `type` it is taken as a car."""
    if "type" not in actor:
        return "car"
    blueprint = actor["type"]
    if not isinstance(blueprint, str):
        raise DataError(
            path, f"other_actors.{actor_id}.type: {blueprint!r} is not a CARLA blueprint id"
        )
    if not blueprint.startswith(VEHICLE_BLUEPRINT):
        return None
    return BLUEPRINT_CLASSES.get(blueprint, "car")


def actor_box(path: Path, actor_id: str, actor: dict, kind: str) -> dict:
    """One vehicle of `other_actors` as a TOPIC_ACTORS entry, right-handed (see the module
    docstring); every number through the shared validator, the reason naming the field."""
    where = f"other_actors.{actor_id}"
    try:
        actor_no = int(actor_id)
    except ValueError:
        raise DataError(path, f"{where}: the actor id {actor_id!r} is not an integer") from None
    pose = _transform_pose(path, f"{where}.transform", _object(path, where, actor, "transform"))
    box_where = f"{where}.bounding_box"
    box = _object(path, where, actor, "bounding_box")
    extent = [
        _number(path, box_where, box, f"extent_{a}", MIN_EXTENT_M, MAX_EXTENT_M) for a in "xyz"
    ]
    if any(f"loc_{a}" in box for a in "xyz"):
        loc = [
            _number(path, box_where, box, f"loc_{a}", -MAX_EXTENT_M, MAX_EXTENT_M) for a in "xyz"
        ]
    else:
        loc = [0.0, 0.0, extent[2]]
    # the box centre, in the actor's CARLA frame, into ours (y negated), then into the world
    centre = pose @ np.array([loc[0], -loc[1], loc[2], 1.0])
    yaw = float(np.arctan2(pose[1, 0], pose[0, 0]))
    if "velocity_vec" in actor:
        vec = _object(path, where, actor, "velocity_vec")
        vx, vy, vz = (
            _number(path, f"{where}.velocity_vec", vec, k, -MAX_SPEED_MS, MAX_SPEED_MS)
            for k in ("vx", "vy", "vz")
        )
        velocity = (vx, -vy, vz)
    else:  # the planar speed alone: along the heading
        speed = _number(path, where, actor, "velocity", -MAX_SPEED_MS, MAX_SPEED_MS)
        velocity = (speed * np.cos(yaw), speed * np.sin(yaw), 0.0)
    return {
        "id": actor_no,
        "class": kind,
        "center": [round(float(v), BOX_DIGITS) for v in centre[:3]],
        "size": [round(2 * e, BOX_DIGITS) for e in extent],
        "yaw": round(yaw, BOX_DIGITS),
        "velocity": [round(float(v), BOX_DIGITS) for v in velocity],
    }


def actors_message(path: Path, other_actors: dict) -> dict:
    """The frame's TOPIC_ACTORS message from its `other_actors`: every vehicle, by id."""
    entries = []
    for actor_id, actor in other_actors.items():
        if not isinstance(actor, dict):
            raise DataError(path, f"other_actors.{actor_id}: is {_kind(actor)}, not an object")
        kind = actor_class(path, actor_id, actor)
        if kind is not None:
            entries.append(actor_box(path, actor_id, actor, kind))
    return {"hazard": None, "actors": sorted(entries, key=lambda e: e["id"])}


def _lidar_mount(path: Path, actor_id: str, actor: dict) -> np.ndarray:
    extent = check_scalar(
        str(path),
        f"other_actors.{actor_id}.bounding_box.extent_z",
        actor["bounding_box"]["extent_z"],
    )
    height = 2 * abs(extent) + LIDAR_ROOF_TOP_M
    return handedness.carla_transform_to_pose(0.0, 0.0, height, 0.0, 0.0, LIDAR_YAW_CORRECTION_DEG)


def _camera_mount() -> np.ndarray:
    body = handedness.carla_transform_to_pose(0.0, 0.0, CAMERA_HEIGHT_M, 0.0, -90.0, 0.0)
    return body @ _OPTICAL_TO_BODY


class _Episode:
    """One episode being read: its folders, agents and the recording they fill."""

    def __init__(self, episode: Path, root: str, ego_id: str, rec: Recording, threshold: float):
        self.episode, self.root, self.rec, self.threshold = episode, root, rec, threshold
        self.lidar_dirs = _sensor_dirs(episode, "LIDAR", root)
        if ego_id not in self.lidar_dirs:
            raise DataError(
                episode,
                f"no {ego_id}_LIDAR folder for the ego (actor {ego_id}); LiDAR folders: "
                f"{', '.join(sorted(d.name for d in self.lidar_dirs.values())) or 'none'}",
            )
        others = sorted((a for a in self.lidar_dirs if a != ego_id), key=int)
        self.agents = {
            ego_id: schema.EGO,
            **{a: f"cav{i}" for i, a in enumerate(others, start=1) if i <= 9},
        }
        self.rgb = _sensor_dirs(episode, "RGB", root).get(ego_id)
        self.image_size: tuple[int, int] | None = None
        self.actors_problem: DataError | None = None  # why the ground truth was left out

    def add_actors(self, path: Path, other_actors: dict, t: int) -> None:
        """The frame's ground truth, unless an earlier frame's left it out; a malformed vehicle
        leaves it out for the episode (optional: the frame's sensors, poses and action stay)."""
        if self.actors_problem is not None:
            return
        try:
            self.rec.actors.append(Stamped(t, actors_message(path, other_actors)))
        except DataError as e:
            self.actors_problem = e
            self.rec.actors = []

    def add_frame(self, path: Path, m: dict, t: int) -> None:
        rec, where = self.rec, str(path)
        ego_id = str(m["ego_vehicle_id"])
        if self.agents.get(ego_id) != schema.EGO:
            raise ValueError(f"ego_vehicle_id {ego_id} differs from the episode's first frame")
        if not isinstance(m["other_actors"], dict):
            raise DataError(path, f"other_actors: is {_kind(m['other_actors'])}, not an object")
        self.add_actors(path, m["other_actors"], t)
        actors = {str(k): v for k, v in m["other_actors"].items()}
        for actor_id, agent in self.agents.items():
            actor = actors.get(actor_id)
            if agent == schema.EGO:
                rec.poses.setdefault(agent, []).append(
                    Stamped(
                        t,
                        _transform_pose(path, "ego_vehicle_transform", m["ego_vehicle_transform"]),
                    )
                )
                speed = actor["velocity"] if actor else m["ego_vehicle_can_speed"]
            elif actor is not None:
                rec.poses.setdefault(agent, []).append(
                    Stamped(
                        t,
                        _transform_pose(
                            path, f"other_actors.{actor_id}.transform", actor["transform"]
                        ),
                    )
                )
                speed = actor["velocity"]
            if agent == schema.EGO or actor is not None:
                rec.speeds.setdefault(agent, []).append(
                    Stamped(t, check_scalar(where, f"speed of actor {actor_id}", speed))
                )
            if actor is not None and agent not in rec.lidar_mounts:
                rec.lidar_mounts[agent] = _lidar_mount(path, actor_id, actor)
            npy = self.lidar_dirs[actor_id] / f"{path.stem}.npy"
            if npy.exists() or npy.is_symlink():
                rec.lidar.setdefault(agent, []).append(Stamped(t, lidar_points(npy, self.root)))
        png = self.rgb / f"{path.stem}.png" if self.rgb is not None else None
        if png is not None and (png.exists() or png.is_symlink()):
            rec.images.setdefault(schema.EGO, []).append(
                Stamped(t, png_to_jpeg(png, self.root, self.image_size))
            )
            if self.image_size is None:
                img = cv2.imdecode(
                    np.frombuffer(rec.images[schema.EGO][0].value, np.uint8), cv2.IMREAD_COLOR
                )
                self.image_size = (img.shape[1], img.shape[0])
        raw = float(m["brake"])
        action = {
            "brake": int(raw >= self.threshold) if np.isfinite(raw) else 0,
            "brake_raw": raw,
            "throttle": m["throttle"],
            "steer": m["steer"],
            "speed": rec.speeds[schema.EGO][-1].value,
        }
        check_action(where, "action", action)
        action["throttle"], action["steer"] = float(action["throttle"]), float(action["steer"])
        rec.actions.append(Stamped(t, action))


def _frame_files(episode: Path, root: str) -> list[Path]:
    folder = episode / MEASUREMENTS
    if not folder.is_dir():
        raise DataError(
            episode,
            f"no {MEASUREMENTS}/ folder: sensor folders without measurements cannot make frames",
        )
    folder_inside(folder, root)
    files = sorted(folder.glob("*.json"), key=lambda p: int(p.stem) if p.stem.isdigit() else -1)
    if not files:
        raise DataError(folder, "empty: no <frame>.json files, so the episode has no frames")
    if not files[0].stem.isdigit():
        raise DataError(files[0], "measurements file name is not a frame number")
    return files


def load_coopernaut(item: SourceItem, options: SourceOptions) -> Recording:
    episode, root = Path(item.path), item.source_root
    folder_inside(episode, root)
    files = _frame_files(episode, root)
    first = _read_json(files[0], root)
    scenario, parts = scenario_of(episode, options)
    info = TrialInfo(scenario, trial_id_for(scenario, *parts), None, "coopernaut", str(episode))
    rec = Recording(info=info, path=str(episode))
    ep = _Episode(episode, root, str(first.get("ego_vehicle_id", "")), rec, options.brake_threshold)
    for path in files:
        m = _read_json(path, root)
        try:
            ep.add_frame(path, m, int(round(int(path.stem) * 1e9 / CARLA_FPS)))
        except (KeyError, TypeError, ValueError) as e:
            raise DataError(path, f"measurements lack a field we read: {e}") from None
    if ep.image_size is not None:
        w, h = ep.image_size
        f = float(w / (2 * np.tan(np.radians(CAMERA_FOV_DEG) / 2)))
        rec.cameras[schema.EGO] = CameraIntrinsics(w, h, f, f, w / 2, h / 2)
        rec.camera_mounts[schema.EGO] = _camera_mount()
    if ep.actors_problem is not None:
        e = ep.actors_problem
        where = f"other_actors of {e.path}"
        leave_out(rec, ACTORS_KIND, "ground-truth objects", where, e.problem)
    ref = rec.lidar.get(schema.EGO, [])
    rec.info = replace(info, rate_hz=measured_rate_hz([s.t_ns for s in ref], CARLA_FPS))
    return rec
