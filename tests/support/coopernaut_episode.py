"""A COOPERNAUT / AutoCast episode folder (docs/data-contract.md §2.3), built as AutoCastSim's
DataLogger writes it, for the adapter's tests and the ingest tests that read one."""

from __future__ import annotations

import json

import cv2
import numpy as np

EGO, CAV = 259, 260
TRUCK, WALKER, BARRIER = 261, 262, 263  # in other_actors only: no sensors
FRAMES = (100, 101, 102, 103)
BRAKE = (0.0, 0.2, 0.7, 1.0)
EXTENT_Z = {EGO: 0.75, CAV: 1.5, TRUCK: 1.9}
EXTENT_XY = {EGO: (2.0, 1.0), CAV: (2.0, 1.0), TRUCK: (3.2, 1.3)}
BOX_LOC = {EGO: (0.25, 0.0, 0.75), CAV: (0.1, 0.2, 1.5), TRUCK: (0.0, 0.0, 1.9)}  # CARLA, local
BLUEPRINT = {
    EGO: "vehicle.tesla.model3",
    CAV: "vehicle.audi.tt",
    TRUCK: "vehicle.carlamotors.carlacola",
    WALKER: "walker.pedestrian.0001",
    BARRIER: "static.prop.streetbarrier",
}
LANDMARKS_RH = np.array(
    [[20.0, 3.0, 0.5], [12.0, -6.0, 1.5], [30.0, 1.0, 0.0]]
)  # ours: y to the left


def _yaw(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def carla_state(actor, i):
    """CARLA (left-handed) location and yaw in degrees of each actor at frame i."""
    return {
        EGO: ((5.0 + i, -2.0, 0.0), 25.0),
        CAV: ((28.0, 6.0 - i, 0.0), 200.0),
        TRUCK: ((40.0, 3.0, 0.1), -90.0),
        WALKER: ((15.0, 9.0, 0.0), 0.0),
        BARRIER: ((18.0, 9.0, 0.0), 0.0),
    }[actor]


def actor_speed(actor):
    return 4.0 + actor - EGO


def _npy_points(actor, i):
    """What AutoCast stores: landmarks in the LiDAR's CARLA frame (yawed +90°, on the roof), z
    negated."""
    (loc, yaw) = carla_state(actor, i)
    landmarks_lh = LANDMARKS_RH * [1, -1, 1]
    vehicle = (_yaw(yaw).T @ (landmarks_lh - loc).T).T
    sensor = (_yaw(90.0).T @ (vehicle - [0.0, 0.0, 2 * EXTENT_Z[actor] + 0.5]).T).T
    sensor[:, 2] *= -1
    return sensor.astype(np.float32)


def _actor(actor, i):
    """One `other_actors` entry as AutoCastSim's DataLogger.compile_other_actors_state writes it:
    the bounding box only for vehicles and walkers, velocity along the heading."""
    (x, y, z), yaw = carla_state(actor, i)
    c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    entry = {
        "type": BLUEPRINT[actor],
        "velocity": actor_speed(actor),
        "velocity_vec": {"vx": actor_speed(actor) * c, "vy": actor_speed(actor) * s, "vz": 0.0},
        "transform": {"x": x, "y": y, "z": z, "roll": 0.0, "pitch": 0.0, "yaw": yaw},
    }
    if actor in BOX_LOC:
        (lx, ly, lz), (ex, ey) = BOX_LOC[actor], EXTENT_XY[actor]
        entry["bounding_box"] = {
            "loc_x": lx,
            "loc_y": ly,
            "loc_z": lz,
            "extent_x": ex,
            "extent_y": ey,
            "extent_z": EXTENT_Z[actor],
        }
    elif actor == WALKER:
        entry["bounding_box"] = {
            "loc_x": 0,
            "loc_y": 0,
            "loc_z": 0,
            "extent_x": 0.2,
            "extent_y": 0.2,
            "extent_z": 0.9,
        }
    return entry


def build_episode(root):
    ep = root / "AutoCast_6" / "Train" / "3" / "episode_00003"
    for sub in ("measurements", f"{EGO}_LIDAR", f"{CAV}_LIDAR", f"{EGO}_RGB", f"{EGO}_LIDARFused"):
        (ep / sub).mkdir(parents=True)
    (ep / "config.json").write_text("{}")
    for i, frame in enumerate(FRAMES):
        (x, y, z), yaw = carla_state(EGO, i)
        m = {
            "ego_vehicle_id": EGO,
            "brake": BRAKE[i],
            "throttle": 0.4,
            "steer": -0.1,
            "ego_vehicle_can_speed": 4.0,
            "ego_velocity": {"vx": 4.0, "vy": 0.0, "vz": 0.0},
            "ego_vehicle_transform": {
                "x": x,
                "y": y,
                "z": z,
                "roll": 0.0,
                "pitch": 0.0,
                "yaw": yaw,
            },
            "other_actors": {str(a): _actor(a, i) for a in BLUEPRINT},
        }
        (ep / "measurements" / f"{frame:05d}.json").write_text(
            json.dumps(m, sort_keys=True, indent=4)
        )
        for a in (EGO, CAV):
            np.save(ep / f"{a}_LIDAR" / f"{frame:05d}.npy", _npy_points(a, i))
        np.save(ep / f"{EGO}_LIDARFused" / f"{frame:05d}.npy", np.zeros((2, 3), np.float32))
        img = np.full((16, 16, 3), 30 * i, np.uint8)
        cv2.imwrite(str(ep / f"{EGO}_RGB" / f"{frame:05d}.png"), img)
    return ep
