"""Generated trials re-recorded in a user's format (tests/support/foreign_formats.py) ingest to the same
samples as the trials themselves: a carla-ros-bridge bag and an AutoCast episode of the same trial
give the same frames, brake labels, agents, poses and LiDAR, and images equal within JPEG
re-encoding (docs/data-contract.md §2.3: ROS 2 images and COOPERNAUT's PNGs are re-encoded)."""

from __future__ import annotations

from support import REPO
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from support.foreign_formats import (
    CARLA_FAR_M,
    BagOptions,
    autocast_parent,
    depth_intrinsics,
    model_depth,
    resample_depth,
    role_of,
    short_name,
    topic_map_toml,
    write_autocast_episode,
    write_carla_bag,
)
from mcap.reader import make_reader

from mmcd_data import schema
from mmcd_data.dataset import shards
from mmcd_data.dataset.samples import decode_npy
from mmcd_data.ingest.dataset import IngestConfig
from mmcd_data.ingest.dataset import run as ingest
from mmcd_data.mcap.trial_io import read_recording
from mmcd_data.sim.generate import GenerateConfig
from mmcd_data.sim.generate import run as generate
from mmcd_data.sim.sensors import CameraSpec, LidarSpec
from mmcd_data.sources import SourceOptions, discover, load
from mmcd_data.trial import CameraIntrinsics

SCENARIOS = ("overtaking", "aerial_left_turn")
# Tolerances: poses and mounts travel as float64 translation + quaternion (≈1e-15); the bridge's
# CarlaEgoVehicleStatus carries brake, throttle, steer and speed as float32 (relative 6e-8).
POSE_TOL = 1e-9
FLOAT32_TOL = 1e-6
# AutoCast points are stored float32 in a frame of their own (its roof mount), so their world
# positions move by float32 rounding of coordinates up to ~100 m: ~1e-5 m.
AUTOCAST_POINT_TOL_M = 1e-4
# One JPEG re-encoding at quality 95 (sources/jpeg.py) of a decoded image: the mean difference
# in 8-bit levels, and the PSNR (a generated 224 × 168 trial measures 1.2 and 41 dB; the worst
# pixel, at a noisy edge, reaches 47 levels, so it is no measure of the copy).
JPEG_MEAN_TOL, JPEG_PSNR_DB = 2.0, 35.0


@pytest.fixture(scope="module")
def world(module_tmp_path):
    root = module_tmp_path
    paths = generate(
        GenerateConfig(
            out=root / "src",
            scenarios=SCENARIOS,
            trials=1,
            frames=4,
            background=2,
            workers=1,
            lidar=LidarSpec(channels=16, azimuths=64),
            camera=CameraSpec(width=48, height=32),
            progress=False,
        )
    )
    ingest(IngestConfig(sources=(str(root / "src"),), out=str(root / "ref"), progress=False))
    return root, {read_recording(p).info.scenario: p for p in paths}


def samples(ds: Path) -> dict[str, dict]:
    out = {}
    for path in sorted((ds / schema.SHARDS_DIR).glob("*.tar")):
        for s in shards.iter_shard(path):
            out[s["__key__"]] = {**s, "meta": json.loads(s[schema.MEMBER_META])}
    return out


def image(jpeg: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).astype(np.float64)


def jpeg_close(a: bytes, b: bytes) -> bool:
    """Two JPEGs of one image, one of them re-encoded: within JPEG_MEAN_TOL and JPEG_PSNR_DB."""
    diff = image(a) - image(b)
    mse = float(np.mean(diff**2))
    psnr = 10 * np.log10(255.0**2 / mse) if mse else np.inf
    return float(np.abs(diff).mean()) <= JPEG_MEAN_TOL and psnr >= JPEG_PSNR_DB


def world_points(meta_agent: dict, lidar: np.ndarray) -> np.ndarray:
    t = np.asarray(meta_agent["pose"]) @ np.asarray(meta_agent["lidar_mount"])
    return lidar[:, :3].astype(np.float64) @ t[:3, :3].T + t[:3, 3]


def carla_copy(root: Path, scenario: str, path: Path, **options) -> tuple[Path, Path]:
    """The trial as a bag under root/<scenario>/, and the topic map that names its scenario."""
    rec = read_recording(path)
    bag = write_carla_bag(
        rec, root / scenario / short_name(rec.info.trial_id, scenario), BagOptions(**options)
    )
    tmap = root / f"{scenario}.toml"
    tmap.write_text(topic_map_toml(scenario))
    return bag, tmap


@pytest.fixture(scope="module")
def carla(world):
    root, paths = world
    out = {}
    for scenario, path in paths.items():
        bag, tmap = carla_copy(root / "carla", scenario, path)
        ds = root / f"ds-carla-{scenario}"
        ingest(IngestConfig(sources=(str(bag),), out=str(ds), topic_map=str(tmap), progress=False))
        out[scenario] = (bag, ds)
    return out


@pytest.fixture(scope="module")
def autocast(world):
    root, paths = world
    out = {}
    for scenario, path in paths.items():
        rec = read_recording(path)
        parent = autocast_parent(root / "autocast" / scenario, scenario)
        result = write_autocast_episode(rec, parent / short_name(rec.info.trial_id, scenario))
        ds = root / f"ds-autocast-{scenario}"
        ingest(IngestConfig(sources=(str(result.episode),), out=str(ds), progress=False))
        out[scenario] = (result, ds)
    return out


def test_roles_are_the_bridge_s_and_the_topic_map_names_each_collaborator():
    assert [role_of(a) for a in ("ego", "cav1", "cav3", "uav2")] == [
        "ego_vehicle",
        "hero1",
        "hero3",
        "drone2",
    ]
    toml = topic_map_toml("red_light")
    assert (
        'scenario = "red_light"' in toml and 'drone1 = "uav1"' in toml and 'hero4 = "cav4"' in toml
    )


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_carla_bag_ingests_to_the_trial_s_own_samples(world, carla, scenario):
    root, paths = world
    ref, got = samples(root / "ref"), samples(carla[scenario][1])
    mine = {k: v for k, v in ref.items() if v["meta"]["scenario"] == scenario}
    assert mine and sorted(got) == sorted(mine)  # same trial id, same frames, none dropped
    for key, r in mine.items():
        g, rm, gm = got[key], r["meta"], got[key]["meta"]
        assert gm["scenario"] == scenario and g[schema.MEMBER_BRAKE] == r[schema.MEMBER_BRAKE]
        assert abs(gm["brake_raw"] - rm["brake_raw"]) <= FLOAT32_TOL
        for field in ("throttle", "steer", "speed"):
            assert abs(gm["action"][field] - rm["action"][field]) <= FLOAT32_TOL
        assert sorted(gm["agents"]) == sorted(rm["agents"])
        for agent, ra in rm["agents"].items():
            ga = gm["agents"][agent]
            for field in ("pose", "lidar_mount", "camera_mount"):
                assert np.abs(np.subtract(ga[field], ra[field])).max() <= POSE_TOL, (agent, field)
            assert ga["camera"] == ra["camera"] and ga["modalities"] == ra["modalities"]
            assert abs(ga["speed"] - ra["speed"]) <= POSE_TOL
            lidar = schema.member(schema.MEMBER_LIDAR, agent)
            assert np.array_equal(decode_npy(g[lidar]), decode_npy(r[lidar]))  # bit for bit
            rgb = schema.member(schema.MEMBER_RGB, agent)
            assert jpeg_close(g[rgb], r[rgb]), agent
        # no ground truth in a user's bag (objects=False): no boxes, no hazard
        assert schema.META_ACTORS not in gm and gm.get("hazard") is None


def test_the_bag_does_not_carry_the_scenario(world, carla):
    root, paths = world
    for scenario, (bag, _) in carla.items():
        blobs = [(bag / "metadata.yaml").read_bytes(), bag.name.encode()]
        for f in bag.glob("*.mcap"):
            with open(f, "rb") as stream:
                reader = make_reader(stream)
                summary = reader.get_summary()
                blobs += [c.topic.encode() for c in summary.channels.values()]
                blobs += [s.data + s.name.encode() for s in summary.schemas.values()]
                blobs += [str(m).encode() for m in reader.iter_metadata()]
                blobs += [m.data for _, _, m in reader.iter_messages()]
        assert not any(scenario.encode() in b for b in blobs), scenario
        # read without a topic map that names it, the bag's scenario is unknown
        rec = load(discover([str(bag)], SourceOptions())[0], SourceOptions())
        assert rec.info.scenario == "unknown"


def test_carla_bag_variants_read_back_as_the_trial(world, tmp_path):
    """Asynchronous-mode transforms (map → sensor) give the same mounts; a bag with only the
    compressed topic keeps our JPEG bytes; the bridge's /carla/objects gives the boxes back."""
    _, paths = world
    src = read_recording(paths["overtaking"])
    bag, tmap = carla_copy(
        tmp_path,
        "overtaking",
        paths["overtaking"],
        async_tf=True,
        compressed=True,
        raw=False,
        objects=True,
    )
    rec = load(discover([str(bag)], SourceOptions())[0], SourceOptions(topic_map=str(tmap)))
    assert rec.agents == src.agents
    for agent in src.agents:
        for mounts in ("lidar_mounts", "camera_mounts"):
            got, want = getattr(rec, mounts)[agent], getattr(src, mounts)[agent]
            assert np.abs(got - want).max() <= 1e-6, (agent, mounts)  # composed from world poses
        assert [s.value for s in rec.images[agent]] == [s.value for s in src.images[agent]]
    # every vehicle's box comes back (the UAV-free scenario: all are cars, vans or trucks)
    for got, want in zip(rec.actors, src.actors):
        by_id = {a["id"]: a for a in got.value["actors"]}
        assert set(by_id) == {a["id"] for a in want.value["actors"]}
        for a in want.value["actors"]:
            b = by_id[a["id"]]
            assert np.allclose(b["center"], a["center"], atol=1e-9)
            assert np.allclose(b["size"], a["size"]) and _angle(b["yaw"] - a["yaw"]) <= 1e-9


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_autocast_episode_ingests_to_the_trial_s_own_samples(world, autocast, scenario):
    root, paths = world
    result, ds = autocast[scenario]
    ref, got = samples(root / "ref"), samples(ds)
    mine = {k: v for k, v in ref.items() if v["meta"]["scenario"] == scenario}
    # AutoCast has three scenes: the others read as unknown, their folder in the id
    by_frame = {g["meta"]["frame"]: g for g in got.values()}
    assert mine and len(by_frame) == len(got) == len(mine)
    if scenario == "overtaking":
        assert sorted(got) == sorted(mine)  # AutoCast_6/0000 → overtaking-0000
    # collaborators are numbered by actor id: ours were given ids in agent order, and a UAV
    # comes back as the next cav (AutoCast has no aerial agents)
    names = {a: f"cav{k}" if a != "ego" else "ego" for k, a in enumerate(result.agents)}
    for r in mine.values():
        rm = r["meta"]
        g = by_frame[rm["frame"]]
        gm = g["meta"]
        assert (
            g[schema.MEMBER_BRAKE] == r[schema.MEMBER_BRAKE] and gm["brake_raw"] == rm["brake_raw"]
        )
        assert sorted(gm["agents"]) == sorted(names[a] for a in rm["agents"])
        for agent, ra in rm["agents"].items():
            ga = gm["agents"][names[agent]]
            assert np.abs(np.subtract(ga["pose"], ra["pose"])).max() <= POSE_TOL, agent
            assert abs(ga["speed"] - ra["speed"]) <= POSE_TOL
            lidar_r = decode_npy(r[schema.member(schema.MEMBER_LIDAR, agent)])
            lidar_g = decode_npy(g[schema.member(schema.MEMBER_LIDAR, names[agent])])
            assert len(lidar_g) == len(lidar_r) and not lidar_g[:, 3].any()  # no intensity
            err = np.abs(world_points(ga, lidar_g) - world_points(ra, lidar_r)).max()
            assert err <= AUTOCAST_POINT_TOL_M, agent
        rgb = schema.member(schema.MEMBER_RGB, "ego")
        assert jpeg_close(g[rgb], r[rgb])
        # the vehicles' boxes come back from other_actors (the UAV is no vehicle there)
        want = sorted((a for a in rm[schema.META_ACTORS] if a["class"] != "uav"), key=_centre)
        have = sorted(gm[schema.META_ACTORS], key=_centre)
        assert len(have) == len(want)
        for a, b in zip(want, have):
            assert a["class"] == b["class"] and np.allclose(a["size"], b["size"], atol=1e-4)
            assert np.allclose(a["center"], b["center"], atol=2e-4)
            assert np.allclose(a["velocity"], b["velocity"], atol=1e-4)


def _angle(radians: float) -> float:
    """|an angle difference| wrapped to [0, π] (a yaw of π and one of −π are the same heading)."""
    return abs((radians + np.pi) % (2 * np.pi) - np.pi)


def _centre(actor: dict) -> tuple:
    return tuple(round(v, 2) for v in actor["center"])


def test_depth_resampling_takes_the_rgb_pixel_each_ray_passes_through():
    rgb = CameraIntrinsics(4, 2, 2.0, 2.0, 2.0, 1.0)
    mm = np.array([[1000, 2000, 3000, 0], [5000, 6000, 7000, 8000]], np.uint16)
    same = resample_depth(mm, rgb, depth_intrinsics(rgb, (4, 2)))
    assert np.array_equal(np.nan_to_num(same), np.nan_to_num(np.where(mm > 0, mm / 1000, np.nan)))
    double = resample_depth(mm, rgb, depth_intrinsics(rgb, (8, 4)))
    assert double.shape == (4, 8) and double[0, 0] == 1.0 and double[3, 7] == 8.0
    assert np.isnan(double[0, 7])  # the RGB pixel has no return
    # a taller depth image of the same horizontal FOV sees above and below the RGB one
    tall = resample_depth(mm, rgb, depth_intrinsics(rgb, (4, 4)))
    assert np.isnan(tall[0]).all() and np.isnan(tall[3]).all() and tall[1, 0] == 1.0


def test_modelled_depth_is_the_ground_plane_under_the_lidar_returns():
    k = CameraIntrinsics(8, 6, 4.0, 4.0, 4.0, 3.0)
    level = np.eye(4)  # optical frame looking along world +y… rotate: z fwd → world x, y down → -z
    level[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    level[2, 3] = 1.5  # 1.5 m above the ground
    depth = model_depth(k, level, 0.0, np.array([[0.0, 0.0, 4.0]]))
    assert (depth[:3] == CARLA_FAR_M).all()  # rows at and above the horizon: sky
    v = 4 + 0.5  # a row below the horizon: the ray meets z = 0 at 1.5 / ((v - cy) / fy)
    assert np.isclose(depth[4, 0], 1.5 / ((v - 3.0) / 4.0))
    assert depth[3, 4] == np.float32(4.0)  # the LiDAR return straight ahead


@pytest.mark.parametrize("depth_source", ["modelled", "resampled"])
def test_a_depth_camera_of_another_resolution_is_ingested(world, tmp_path, depth_source):
    """A bag's depth camera at 80 × 60 beside a 48 × 32 RGB camera, with its own camera_info: the
    trial is kept, and every camera has a depth channel. Resampled from the trial's own depth, it
    comes back as that depth where both have a return; modelled, the ground below the horizon has
    depth (the sky, at CARLA's 1000 m, is beyond what uint16 mm holds: no return)."""
    root, paths = world
    path = paths["overtaking"]
    if depth_source == "resampled":
        (path,) = generate(
            GenerateConfig(
                out=tmp_path / "src",
                scenarios=("overtaking",),
                trials=1,
                frames=3,
                background=1,
                workers=1,
                lidar=LidarSpec(channels=8, azimuths=32),
                camera=CameraSpec(width=48, height=32),
                progress=False,
                depth=True,
            )
        )
    src = read_recording(path)
    bag, tmap = carla_copy(tmp_path / "carla", "overtaking", path, depth=(80, 60))
    ds = tmp_path / "ds"
    report = ingest(
        IngestConfig(sources=(str(bag),), out=str(ds), topic_map=str(tmap), progress=False)
    )
    rejected = [q for q in report.quarantine if q.get("severity") != "note"]
    assert not rejected and (ds / schema.TRIALS_DIR / "overtaking-0000.mcap").exists(), rejected
    got = samples(ds)
    assert got
    for s in got.values():
        for agent in s["meta"]["agents"]:
            depth = decode_npy(s[schema.member(schema.MEMBER_DEPTH, agent)]).astype(np.int64)
            assert depth.shape == (32, 48)
            if depth_source == "modelled":
                assert (depth > 0).mean() > 0.3
                continue
            want = next(d.value for d in src.depth[agent] if d.t_ns == s["meta"]["t_ns"])
            both = (depth > 0) & (want > 0)
            assert both.mean() >= (want > 0).mean() - 0.01
            assert np.abs(depth - want)[both].max() <= 1  # mm


def test_foreign_copy_writes_one_folder_per_scenario(world, tmp_path):
    root, paths = world
    out = tmp_path / "copy"
    run = subprocess.run(
        [sys.executable, "bench/foreign_copy.py", str(root / "src"), str(out), "--format", "carla"],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert run.returncode == 0, run.stderr
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == sorted([*SCENARIOS, "topic_maps"])
    for scenario in SCENARIOS:
        assert (out / scenario / "0000" / "metadata.yaml").is_file()
        assert f'scenario = "{scenario}"' in (out / "topic_maps" / f"{scenario}.toml").read_text()
    index = json.loads((out / "index.json").read_text())
    assert sorted(t["trial_id"] for t in index["trials"]) == sorted(f"{s}-0000" for s in SCENARIOS)
    lines = run.stdout.splitlines()
    assert all(any(line.startswith(f"{s}-0000: ") for line in lines) for s in SCENARIOS)
    summary = json.loads(lines[-1])
    assert summary["trials"] == 2 and summary["format"] == "carla" and summary["wall_s"] > 0
    again = subprocess.run(
        [sys.executable, "bench/foreign_copy.py", str(root / "src"), str(out)],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert again.returncode != 0 and "not empty" in again.stderr


def test_the_same_trial_gives_the_same_bag_bytes(world, tmp_path):
    """No wall clock in a copy: a benchmark's foreign copy is reproducible."""
    _, paths = world
    a, _ = carla_copy(tmp_path / "a", "overtaking", paths["overtaking"], depth=(80, 60))
    b, _ = carla_copy(tmp_path / "b", "overtaking", paths["overtaking"], depth=(80, 60))
    for name in ("metadata.yaml", f"{a.name}_0.mcap"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
