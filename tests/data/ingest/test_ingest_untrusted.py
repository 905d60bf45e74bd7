"""Ingest trusts nothing it was not given: every defect below is quarantined with a reason that
names the file (and frame), the valid trial beside it is written whole, and nothing outside the
source root is ever opened (a FIFO there would show it)."""

from __future__ import annotations

import json
import os
import threading
import time

import numpy as np
import pytest
from support.ros2_synthetic import CAV_MOUNT, EGO_MOUNT, LANDMARKS, write_carla_bag
from support.synthetic_trial import make_trial
from support.ingest_sources import rewrite_mcap
from support.coopernaut_episode import CAV, EGO, FRAMES, build_episode

from mmcd_data import schema
from mmcd_data.dataset.manifest import read_absent, read_manifest
from mmcd_data.dataset.samples import decode_npy
from mmcd_data.ingest.dataset import IngestConfig, run
from mmcd_data.mcap.trial_io import write_trial

GOOD = "overtaking-0000"


def ingest(src, out, **kw):
    return run(IngestConfig(sources=tuple(str(s) for s in src), out=str(out), progress=False, **kw))


def entries(ds):
    return [json.loads(line) for line in (ds / schema.QUARANTINE).read_text().splitlines()]


def good_and(tmp_path, build):
    """A source folder with one valid MCAP trial and whatever `build(src)` adds; → (src,
    bad path)."""
    src = tmp_path / "src"
    src.mkdir(exist_ok=True)
    write_trial(make_trial(n_frames=3), src / f"{GOOD}.mcap")
    return src, build(src)


def assert_refused(tmp_path, src, path, *words, stage=None):
    """The bad source is quarantined once with `words` in the reason; the good trial is whole."""
    report = ingest([src], tmp_path / "ds")
    assert report.trials == [GOOD]
    rows = read_manifest(tmp_path / "ds" / schema.MANIFEST)
    assert len(rows) == 3 and {r["trial_id"] for r in rows} == {GOOD}
    refused = [e for e in entries(tmp_path / "ds") if e.get("severity") != "note"]
    assert len(refused) == 1, refused
    assert refused[0]["path"] == str(path), refused[0]
    for w in words:
        assert w in refused[0]["problem"], refused[0]["problem"]
    if stage:
        assert refused[0]["stage"] == stage
    return refused[0]


class FifoSpy:
    """A FIFO that reports whether anyone opened it: a reader blocks in open() until a writer
    comes, so a thread polls with a non-blocking writer open, which succeeds only then (and lets
    that reader go on, to EOF). Opening it is what the tests below forbid."""

    def __init__(self, path):
        self.path, self.opened, self._stop = str(path), False, False
        os.mkfifo(self.path)
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def _watch(self):
        while not self._stop:
            try:
                os.close(os.open(self.path, os.O_WRONLY | os.O_NONBLOCK))
                self.opened = True
            except OSError:
                pass
            time.sleep(0.005)

    def close(self):
        self._stop = True
        self._thread.join()


# --- 1. symlinks that leave the source ------------------------------------------------------------
def test_coopernaut_symlink_to_a_valid_array_outside_is_refused(tmp_path):
    outside = tmp_path / "elsewhere.npy"
    np.save(outside, np.ones((5, 3), np.float32))

    def build(src):
        ep = build_episode(src / "cn")
        link = ep / f"{CAV}_LIDAR" / f"{FRAMES[3]:05d}.npy"
        link.unlink()
        link.symlink_to(outside)
        return link

    src, link = good_and(tmp_path, build)
    assert_refused(
        tmp_path, src, link, "a symlink to", str(outside), "outside the source", stage="fingerprint"
    )


@pytest.mark.parametrize("where", ["coopernaut", "mcap", "bag_file"])
def test_no_file_outside_the_source_root_is_opened(tmp_path, where):
    spy = FifoSpy(tmp_path / "outside.fifo")
    try:

        def build(src):
            if where == "coopernaut":
                link = build_episode(src / "cn") / f"{EGO}_RGB" / f"{FRAMES[0]:05d}.png"
                link.unlink()
            elif where == "mcap":
                link = src / "overtaking-0005.mcap"
            else:  # a rosbag2 folder whose file is a symlink out
                (src / "bag").mkdir()
                (src / "bag" / "metadata.yaml").write_text(
                    "rosbag2_bagfile_information:\n  storage_identifier: mcap\n"
                    "  relative_file_paths: [d.mcap]\n"
                )
                link = src / "bag" / "d.mcap"
            link.symlink_to(spy.path)
            return link

        src, link = good_and(tmp_path, build)
        try:
            assert_refused(tmp_path, src, link, "outside the source", "not read")
        finally:  # checked first: opening it is the failure this test is about
            time.sleep(0.05)
            assert not spy.opened, f"{spy.path}, outside the source root, was opened"
    finally:
        spy.close()


def test_bag_listing_a_file_outside_its_root_is_refused(tmp_path):
    write_carla_bag(tmp_path / "outside.mcap")

    def build(src):
        (src / "bag").mkdir()
        (src / "bag" / "metadata.yaml").write_text(
            "rosbag2_bagfile_information:\n  storage_identifier: mcap\n"
            "  relative_file_paths: [../../outside.mcap]\n"
        )
        return src / "bag" / "../../outside.mcap"

    src, path = good_and(tmp_path, build)
    assert_refused(tmp_path, src, path, "resolves to", "outside the source", stage="load")


def test_symlink_inside_the_source_is_followed(tmp_path):
    ep = build_episode(tmp_path / "cn")
    link = ep / f"{CAV}_LIDAR" / f"{FRAMES[3]:05d}.npy"
    (tmp_path / "cn" / "kept.npy").write_bytes(link.read_bytes())
    link.unlink()
    link.symlink_to(tmp_path / "cn" / "kept.npy")
    report = ingest([tmp_path / "cn"], tmp_path / "ds")
    assert len(report.trials) == 1 and report.samples == len(FRAMES)


# --- 2. non-finite or out-of-range numbers --------------------------------------------------------
@pytest.mark.parametrize(
    "field,value,words",
    [
        ("throttle", float("nan"), "throttle: nan is not finite"),
        ("brake", float("nan"), "brake_raw: nan is not finite"),
        ("steer", 3.0, "steer: 3.0 is outside [-1.0, 1.0]"),
        ("ego_vehicle_can_speed", float("inf"), "not finite"),
    ],
)
def test_coopernaut_bad_number_in_measurements_is_refused(tmp_path, field, value, words):
    def build(src):
        ep = build_episode(src / "cn")
        path = ep / "measurements" / f"{FRAMES[2]:05d}.json"
        m = json.loads(path.read_text())
        m[field] = value
        if field == "ego_vehicle_can_speed":
            m["other_actors"].pop(str(EGO))
        path.write_text(json.dumps(m))
        return path

    src, path = good_and(tmp_path, build)
    assert_refused(tmp_path, src, path, words, stage="load")


def test_coopernaut_nan_pose_names_the_file(tmp_path):
    def build(src):
        path = build_episode(src / "cn") / "measurements" / f"{FRAMES[1]:05d}.json"
        m = json.loads(path.read_text())
        m["other_actors"][str(CAV)]["transform"]["yaw"] = float("nan")
        path.write_text(json.dumps(m))
        return path

    src, path = good_and(tmp_path, build)
    assert_refused(tmp_path, src, path, f"other_actors.{CAV}.transform yaw: nan is not finite")


def test_ros2_nan_sensor_mount_is_refused(tmp_path):
    mount = EGO_MOUNT.copy()
    mount[0, 3] = np.nan
    src, path = good_and(
        tmp_path, lambda src: write_carla_bag(src / "nanmount.mcap", ego_mount=mount)
    )
    assert_refused(
        tmp_path, src, path, "/tf", "ego_vehicle → ego_vehicle/lidar", "not finite", stage="load"
    )


def test_ros2_quaternion_of_norm_three_is_refused_and_a_small_offset_noted(tmp_path):
    src, path = good_and(
        tmp_path, lambda src: write_carla_bag(src / "norm3.mcap", odom_quat_scale=3.0)
    )
    assert_refused(
        tmp_path, src, path, "/carla/ego_vehicle/odometry", "has norm 3", "not a rotation"
    )
    write_carla_bag(tmp_path / "src" / "norm3.mcap", odom_quat_scale=1.0 + 2e-4)
    ingest([tmp_path / "src"], tmp_path / "ds2")
    notes = [e for e in entries(tmp_path / "ds2") if e.get("note") == "quaternions_normalised"]
    assert len(notes) == 1 and notes[0]["severity"] == "note" and notes[0]["path"] == str(path)
    assert "5 quaternion(s) off unit norm by up to 2.0e-04 were normalised" in notes[0]["problem"]
    assert (
        "| `quaternions normalised` | in 1 trial(s) |"
        in (tmp_path / "ds2" / schema.DATASET_CARD).read_text()
    )


def test_mcap_quaternion_far_from_unit_is_refused(tmp_path):
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

    def scale_rotations(topic, t, data):
        if topic != schema.TOPIC_TF:
            return t, data
        msg = FrameTransforms.FromString(data)
        for tf in msg.transforms:
            tf.rotation.w *= 3.0
        return t, msg.SerializeToString()

    def build(src):
        write_trial(make_trial(n_frames=3, trial_id="overtaking-0009"), tmp_path / "orig.mcap")
        rewrite_mcap(tmp_path / "orig.mcap", src / "overtaking-0009.mcap", scale_rotations)
        return src / "overtaking-0009.mcap"

    src, path = good_and(tmp_path, build)
    assert_refused(tmp_path, src, path, "/tf", "has norm 3", stage="load")


# --- 3. an episode that yields no trial is reported -----------------------------------------------
@pytest.mark.parametrize("how", ["empty_measurements", "no_measurements"])
def test_episode_without_frames_gets_an_entry(tmp_path, how):
    def build(src):
        ep = build_episode(src / "cn")
        for f in (ep / "measurements").iterdir():
            f.unlink()
        if how == "no_measurements":
            (ep / "measurements").rmdir()
            return ep
        return ep / "measurements"

    src, path = good_and(tmp_path, build)
    assert_refused(
        tmp_path,
        src,
        path,
        "no <frame>.json" if how == "empty_measurements" else "no measurements/",
    )


# --- 4. a missing modality is said, and refused when required -------------------------------------
def _without_ego_rgb(src):
    ep = build_episode(src / "cn")
    for f in (ep / f"{EGO}_RGB").iterdir():
        f.unlink()
    (ep / f"{EGO}_RGB").rmdir()
    return ep


def _mcap_without_ego_lidar(src):
    t = make_trial(n_frames=3, trial_id="overtaking-0009")
    for f in t.frames:
        f.agents["ego"].lidar = None
    write_trial(t, src / "overtaking-0009.mcap")
    return src / "overtaking-0009.mcap"


@pytest.mark.parametrize(
    "build,absent,require",
    [(_without_ego_rgb, "ego.rgb", "rgb"), (_mcap_without_ego_lidar, "ego.lidar", "lidar,rgb")],
)
def test_missing_modality_is_noted_and_refused_when_required(tmp_path, build, absent, require):
    src, path = good_and(tmp_path, build)
    report = ingest([src], tmp_path / "ds")
    assert len(report.trials) == 2
    (note,) = [e for e in entries(tmp_path / "ds") if e.get("absent") == absent]
    assert note["severity"] == "note" and note["path"] == str(path)
    agent, _, modality = absent.partition(".")
    assert (
        f"| `{agent} {modality} absent` | in 1 trial(s) |"
        in (tmp_path / "ds" / schema.DATASET_CARD).read_text()
    )
    (tid,) = read_absent(tmp_path / "ds" / schema.MANIFEST)[absent]
    rows = [r for r in read_manifest(tmp_path / "ds" / schema.MANIFEST) if r["trial_id"] == tid]
    assert rows and all(
        f"{absent}.{'jpg' if modality == 'rgb' else 'npy'}" not in r["sizes"] for r in rows
    )
    report = ingest([src], tmp_path / "req", require=require)
    assert report.trials == [GOOD]
    (refused,) = [e for e in entries(tmp_path / "req") if e.get("severity") != "note"]
    assert refused["path"] == str(path) and refused["problem"].startswith(
        f"{agent} has no {modality} messages"
    )
    assert f"--require names {absent}" in refused["problem"]


# --- 5. carla-ros-bridge asynchronous mode: mounts from map -------------------------------------
def test_async_bridge_mounts_are_composed_with_the_vehicle_pose(tmp_path):
    from mmcd_data.sources import FORMAT_ROSBAG2, SourceItem, SourceOptions, load

    rec = load(
        SourceItem(str(write_carla_bag(tmp_path / "async.mcap", async_tf=True)), FORMAT_ROSBAG2),
        SourceOptions(),
    )
    assert np.allclose(rec.lidar_mounts["ego"], EGO_MOUNT, atol=1e-9)
    assert np.allclose(rec.lidar_mounts["cav1"], CAV_MOUNT, atol=1e-9)
    report = ingest([tmp_path / "async.mcap"], tmp_path / "ds")
    assert report.samples == 5
    import webdataset as wds

    urls = sorted(str(p) for p in (tmp_path / "ds" / schema.SHARDS_DIR).glob("*.tar"))
    for s in wds.WebDataset(urls, shardshuffle=False):
        meta = json.loads(s["meta.json"])
        for agent in ("ego", "cav1"):
            m = np.array(meta["agents"][agent]["pose"]) @ np.array(
                meta["agents"][agent]["lidar_mount"]
            )
            pts = decode_npy(s[f"{agent}.lidar.npy"])
            assert np.abs((m[:3, :3] @ pts[:, :3].T).T + m[:3, 3] - LANDMARKS).max() < 1e-5


# --- 6. reasons that name the file, frame and real cause ------------------------------------------
@pytest.mark.parametrize(
    "defect,words",
    [
        (
            "truncated",
            "truncated .npy: its header says (3, 3) float32 (36 bytes), the file holds 20",
        ),
        ("empty", "empty file (0 bytes)"),
        ("text", "not a .npy array: no NumPy header"),
        ("wrong_shape", "wrong shape (3, 5)"),
        ("wrong_dtype", "wrong dtype int32"),
        ("nan_point", "points: 1 of 3 points are NaN or infinite"),
    ],
)
def test_coopernaut_npy_reason_names_file_and_cause(tmp_path, defect, words):
    def build(src):
        path = build_episode(src / "cn") / f"{CAV}_LIDAR" / f"{FRAMES[2]:05d}.npy"
        data = path.read_bytes()
        if defect == "truncated":
            path.write_bytes(data[:-16])
        elif defect == "empty":
            path.write_bytes(b"")
        elif defect == "text":  # reached through a symlink inside the source
            path.unlink()
            (src / "cn" / "notes.txt").write_text("x y z\n1 2 3\n")
            path.symlink_to(src / "cn" / "notes.txt")
        elif defect == "wrong_shape":
            np.save(path, np.zeros((3, 5), np.float32))
        elif defect == "wrong_dtype":
            np.save(path, np.zeros((3, 3), np.int32))
        else:
            arr = np.load(path)
            arr[1, 0] = np.nan
            np.save(path, arr)
        return path

    src, path = good_and(tmp_path, build)
    assert_refused(tmp_path, src, path, words, stage="load")


def test_coopernaut_png_defects_name_the_file_and_capture_decoder_noise(tmp_path, capfd):
    import cv2

    def build(src):
        rgb = build_episode(src / "cn") / f"{EGO}_RGB"
        cv2.imwrite(str(rgb / f"{FRAMES[3]:05d}.png"), np.zeros((20, 16, 3), np.uint8))
        return rgb / f"{FRAMES[3]:05d}.png"

    src, path = good_and(tmp_path, build)
    assert_refused(tmp_path, src, path, "image is 16x20, the episode's first is 16x16")
    png = bytearray(path.read_bytes())
    png[60] ^= 0xFF  # a byte of the IDAT chunk: its CRC no longer matches
    path.write_bytes(bytes(png))
    capfd.readouterr()
    assert_refused(tmp_path / "again", src, path, "not a readable PNG image (libpng error: IDAT")
    assert "libpng" not in capfd.readouterr().err  # captured into the reason, not printed


def test_jpeg_that_decodes_only_with_libjpeg_warnings_is_corrupt(capfd):
    from support.synthetic_trial import make_jpeg

    from mmcd_data.errors import DataError
    from mmcd_data.recording.validate import check_jpeg

    data = make_jpeg(1)
    check_jpeg("t.mcap", "/ego/camera message 0", data, (32, 24))
    with pytest.raises(DataError, match="Corrupt JPEG data: premature end of data segment"):
        check_jpeg(
            "t.mcap", "/ego/camera message 0", data[: len(data) // 2] + b"\xff\xd9", (32, 24)
        )
    assert "Corrupt JPEG" not in capfd.readouterr().err


def test_notes_of_a_kept_trial_survive_a_resumed_run(tmp_path):
    src, path = good_and(tmp_path, _without_ego_rgb)
    ingest([src], tmp_path / "ds")
    first = entries(tmp_path / "ds")
    again = ingest([src], tmp_path / "ds")
    assert len(again.skipped) == 2 and entries(tmp_path / "ds") == first
    assert read_absent(tmp_path / "ds" / schema.MANIFEST)["ego.rgb"] == [
        "overtaking-Train-3-episode_00003"
    ]


@pytest.mark.parametrize("name", ["overtaking-0009.mcap", "bag/d.mcap"])
def test_zero_byte_recording_is_called_empty(tmp_path, name):
    def build(src):
        path = src / name
        path.parent.mkdir(exist_ok=True)
        path.write_bytes(b"")
        if name.startswith("bag/"):
            (src / "bag" / "metadata.yaml").write_text(
                "rosbag2_bagfile_information:\n  storage_identifier: mcap\n"
                "  relative_file_paths: [d.mcap]\n"
            )
        return path

    src, path = good_and(tmp_path, build)
    assert_refused(tmp_path, src, path, "empty file (0 bytes)", stage="load")


def test_a_source_named_through_a_symlink_is_followed(tmp_path):
    """The path given on the command line is the root, symlink or not (what the user pointed at)."""
    write_trial(make_trial(n_frames=3), tmp_path / "real" / f"{GOOD}.mcap")
    (tmp_path / "link").symlink_to(tmp_path / "real")
    assert ingest([tmp_path / "link"], tmp_path / "ds").trials == [GOOD]


def test_a_duplicate_that_is_not_kept_leaves_no_note(tmp_path):
    src, path = good_and(tmp_path, _mcap_without_ego_lidar)
    t = make_trial(n_frames=3, trial_id="overtaking-0009")
    for f in t.frames:
        f.agents["ego"].lidar = None
    write_trial(t, tmp_path / "zz-duplicate.mcap")  # after src in discovery order: loses the claim
    ingest([src, tmp_path / "zz-duplicate.mcap"], tmp_path / "ds")
    got = entries(tmp_path / "ds")
    assert [e["path"] for e in got if e.get("severity") == "note"] == [str(path)]
    assert any(
        "duplicate trial_id" in e["problem"] and e["path"] == str(tmp_path / "zz-duplicate.mcap")
        for e in got
    )
