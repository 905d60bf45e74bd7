"""COOPERNAUT / AutoCast episode folders → `Recording` (DESIGN §3).

Layout (AutoCastSim AVR/DataLogger.py, read by COOPERNAUT utils/point_transformer_loader.py):
`AutoCast_{6,8,10}/{Train,Val}/<trace>/episode_<n>/` holding
- `measurements/<frame:05d>.json`, one per recorded CARLA frame, of which we read
  `ego_vehicle_id`; `ego_vehicle_transform` {x, y, z, roll, pitch, yaw} (CARLA: metres, degrees,
  left-handed); `brake` (continuous, 0…1), `throttle`, `steer`; `ego_vehicle_can_speed` (m/s);
  `other_actors` {actor id: {transform, velocity (m/s, planar), bounding_box {extent_z, …}}}
  (it lists the ego too);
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
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np

from mmcd_data import schema
from mmcd_data.errors import DataError
from mmcd_data.sources import handedness
from mmcd_data.sources.naming import UNKNOWN_SCENARIO, measured_rate_hz, trial_id_for
from mmcd_data.sources.options import SourceItem, SourceOptions
from mmcd_data.sources.ros2_decode import encode_jpeg
from mmcd_data.trial import CameraIntrinsics, Recording, Stamped, TrialInfo

AUTOCAST_SCENARIOS = {6: "overtaking", 8: "left_turn", 10: "red_light"}
AUTOCAST_DIR_RE = re.compile(r"^AutoCast_(\d+)")
CARLA_FPS = 20.0
LIDAR_ROOF_TOP_M = 0.5
LIDAR_YAW_CORRECTION_DEG = 90.0
CAMERA_HEIGHT_M = 50.0  # Utils.LidarRange: the BEV camera sits this far above the car
CAMERA_FOV_DEG = 90.0
MEASUREMENTS = "measurements"
_OPTICAL_TO_BODY = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)


def is_episode(path: Path) -> bool:
    return (path / MEASUREMENTS).is_dir() and any((path / MEASUREMENTS).glob("*.json"))


def scenario_of(path: Path, options: SourceOptions) -> tuple[str, list[str]]:
    """(scenario, id parts after the AutoCast_N folder) for an episode folder."""
    parts = path.resolve().parts
    for i in range(len(parts) - 1, -1, -1):
        m = AUTOCAST_DIR_RE.match(parts[i])
        if m and int(m.group(1)) in AUTOCAST_SCENARIOS:
            return options.scenario or AUTOCAST_SCENARIOS[int(m.group(1))], list(parts[i + 1:])
    return options.scenario or UNKNOWN_SCENARIO, list(parts[-2:])


def load_npy(path: Path) -> np.ndarray:
    """A LiDAR .npy: plain numeric (N, 3|4) array, never unpickled."""
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as e:  # numpy's refusal of pickled content
        raise DataError(path, f"not a plain .npy array, refused to unpickle ({e})") from None
    except OSError as e:
        raise DataError(path, f"cannot read .npy ({e})") from None
    if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.shape[1] not in (3, 4) or arr.dtype.kind != "f":
        raise DataError(path, f"expected a float (N, 3) or (N, 4) point array, got {getattr(arr, 'shape', '?')} "
                              f"{getattr(arr, 'dtype', type(arr).__name__)}")
    return arr


def lidar_points(path: Path) -> np.ndarray:
    """AutoCast .npy → (N, 4) float32 x, y, z, intensity in our right-handed LiDAR frame."""
    arr = load_npy(path)
    pts = np.zeros((len(arr), 4), dtype=schema.LIDAR_DTYPE)
    pts[:, :3] = arr[:, :3]
    if arr.shape[1] == 4:
        pts[:, 3] = arr[:, 3]
    pts[:, 2] = -pts[:, 2]  # undo AutoCast's stored z negation
    return handedness.points_to_right_handed(pts)


def png_to_jpeg(path: Path) -> bytes:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(path, "not a readable PNG image")
    return encode_jpeg(img)


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise DataError(path, f"not a readable measurements JSON ({e})") from None


def _sensor_dirs(episode: Path, sensor: str) -> dict[str, Path]:
    """actor id → its `<id>_<sensor>` folder."""
    return {d.name.split("_", 1)[0]: d for d in episode.iterdir()
            if d.is_dir() and d.name.split("_", 1)[-1] == sensor and d.name.split("_", 1)[0].isdigit()}


def _transform_pose(transform: dict) -> np.ndarray:
    return handedness.carla_transform_to_pose(
        float(transform["x"]), float(transform["y"]), float(transform["z"]), float(transform.get("roll", 0.0)),
        float(transform.get("pitch", 0.0)), float(transform["yaw"]))


def _lidar_mount(actor: dict) -> np.ndarray:
    height = 2 * abs(float(actor["bounding_box"]["extent_z"])) + LIDAR_ROOF_TOP_M
    return handedness.carla_transform_to_pose(0.0, 0.0, height, 0.0, 0.0, LIDAR_YAW_CORRECTION_DEG)


def _camera_mount() -> np.ndarray:
    body = handedness.carla_transform_to_pose(0.0, 0.0, CAMERA_HEIGHT_M, 0.0, -90.0, 0.0)
    return body @ _OPTICAL_TO_BODY


def _add_frame(rec: Recording, m: dict, t: int, agents: dict[str, str], lidar_dirs: dict[str, Path],
               rgb: Path | None, stem: str, threshold: float) -> None:
    ego_id = str(m["ego_vehicle_id"])
    if agents.get(ego_id) != schema.EGO:
        raise ValueError(f"ego_vehicle_id {ego_id} differs from the episode's first frame")
    actors = {str(k): v for k, v in m["other_actors"].items()}
    for actor_id, agent in agents.items():
        actor = actors.get(actor_id)
        if agent == schema.EGO:
            rec.poses.setdefault(agent, []).append(Stamped(t, _transform_pose(m["ego_vehicle_transform"])))
            speed = float(actor["velocity"]) if actor else float(m.get("ego_vehicle_can_speed", 0.0))
            rec.speeds.setdefault(agent, []).append(Stamped(t, speed))
        elif actor is not None:
            rec.poses.setdefault(agent, []).append(Stamped(t, _transform_pose(actor["transform"])))
            rec.speeds.setdefault(agent, []).append(Stamped(t, float(actor["velocity"])))
        if actor is not None and agent not in rec.lidar_mounts:
            rec.lidar_mounts[agent] = _lidar_mount(actor)
        npy = lidar_dirs[actor_id] / f"{stem}.npy"
        if npy.exists():
            rec.lidar.setdefault(agent, []).append(Stamped(t, lidar_points(npy)))
    if rgb is not None and (rgb / f"{stem}.png").exists():
        rec.images.setdefault(schema.EGO, []).append(Stamped(t, png_to_jpeg(rgb / f"{stem}.png")))
    raw = float(m["brake"])
    ego_speed = rec.speeds[schema.EGO][-1].value
    rec.actions.append(Stamped(t, {"brake": int(raw >= threshold), "brake_raw": raw, "throttle": float(m["throttle"]),
                                   "steer": float(m["steer"]), "speed": ego_speed}))


def load_coopernaut(item: SourceItem, options: SourceOptions) -> Recording:
    episode = Path(item.path)
    files = sorted((episode / MEASUREMENTS).glob("*.json"), key=lambda p: int(p.stem) if p.stem.isdigit() else -1)
    if not files or not files[0].stem.isdigit():
        raise DataError(episode, "no measurements/<frame>.json files")
    first = _read_json(files[0])
    ego_id = str(first.get("ego_vehicle_id", ""))
    lidar_dirs = _sensor_dirs(episode, "LIDAR")
    if ego_id not in lidar_dirs:
        raise DataError(episode, f"no {ego_id}_LIDAR folder for the ego (actor {ego_id}); "
                                 f"LiDAR folders: {', '.join(sorted(d.name for d in lidar_dirs.values())) or 'none'}")
    others = sorted((a for a in lidar_dirs if a != ego_id), key=int)
    agents = {ego_id: schema.EGO, **{a: f"cav{i}" for i, a in enumerate(others, start=1) if i <= 9}}
    rgb = _sensor_dirs(episode, "RGB").get(ego_id)
    scenario, parts = scenario_of(episode, options)
    info = TrialInfo(scenario, trial_id_for(scenario, *parts), None, "coopernaut", str(episode))
    rec = Recording(info=info, path=str(episode))
    for path in files:
        m = _read_json(path)
        try:
            _add_frame(rec, m, int(round(int(path.stem) * 1e9 / CARLA_FPS)), agents, lidar_dirs, rgb, path.stem,
                       options.brake_threshold)
        except (KeyError, TypeError, ValueError) as e:
            raise DataError(path, f"measurements lack a field we read: {e}") from None
    if rgb is not None and schema.EGO in rec.images:
        h, w = cv2.imdecode(np.frombuffer(rec.images[schema.EGO][0].value, np.uint8), cv2.IMREAD_COLOR).shape[:2]
        f = float(w / (2 * np.tan(np.radians(CAMERA_FOV_DEG) / 2)))
        rec.cameras[schema.EGO] = CameraIntrinsics(w, h, f, f, w / 2, h / 2)
        rec.camera_mounts[schema.EGO] = _camera_mount()
    ref = rec.lidar.get(schema.EGO, [])
    rec.info = TrialInfo(info.scenario, info.trial_id, None, info.source, info.origin,
                         measured_rate_hz([s.t_ns for s in ref], CARLA_FPS))
    return rec
