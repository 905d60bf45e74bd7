"""Synchronisation onto ego frames, range filtering, downsampling, and validation
(docs/data-contract.md §1, docs/reliability.md §1)."""

import numpy as np
import pytest
from support.synthetic_trial import make_recording
from support.synthetic_trial import PERIOD_NS, make_jpeg, make_points

from mmcd_data import schema
from mmcd_data.errors import DataError
from mmcd_data.recording.sync import SyncConfig, downsample, match_nearest, synchronise
from mmcd_data.recording.validate import validate_recording
from mmcd_data.trial import Stamped


def test_match_nearest_within_tolerance():
    stream = np.array([0, 90, 210, 400])
    frames = np.array([0, 100, 200, 300])
    assert match_nearest(stream, frames, 50).tolist() == [0, 1, 2, -1]
    assert match_nearest(np.array([], dtype=np.int64), frames, 50).tolist() == [-1] * 4


def test_frames_at_ego_lidar_times_and_jittered_collaborator_matched():
    rec = make_recording(n_frames=6, jitter_ns=30_000_000)  # 30 ms late: within half of 100 ms
    trial = synchronise(rec, SyncConfig())
    assert [f.t_ns for f in trial.frames] == [i * PERIOD_NS for i in range(6)]
    assert [f.index for f in trial.frames] == list(range(6))
    cav = trial.frames[2].agents["cav1"]
    assert cav.t_ns["lidar"] == 2 * PERIOD_NS + 30_000_000
    assert np.array_equal(cav.lidar, rec.lidar["cav1"][2].value)
    assert cav.rgb_jpeg == rec.images["cav1"][2].value


def test_collaborator_beyond_tolerance_is_absent_not_filled():
    rec = make_recording(n_frames=4, jitter_ns=60_000_000)  # 60 ms: beyond half a period
    trial = synchronise(rec, SyncConfig())
    # frame 0's nearest cav1 scan is 60 ms away: not matched; later frames match the previous scan
    # (40 ms)
    assert "cav1" not in trial.frames[0].agents
    assert trial.frames[1].agents["cav1"].t_ns["lidar"] == 60_000_000


def test_collaborator_out_of_comm_range_dropped_per_frame():
    rec = make_recording(
        n_frames=3, agents=("ego", "cav1", "cav2"), offsets_m={"cav1": 20.0, "cav2": 200.0}
    )
    trial = synchronise(rec, SyncConfig(comm_range_m=150.0))
    for f in trial.frames:
        assert set(f.agents) == {"ego", "cav1"}
    trial = synchronise(rec, SyncConfig(comm_range_m=250.0))
    assert set(trial.frames[0].agents) == {"ego", "cav1", "cav2"}


def test_frame_without_ego_action_dropped_and_reported():
    rec = make_recording(n_frames=5)
    del rec.actions[2]
    problems: list[str] = []
    trial = synchronise(rec, SyncConfig(), problems)
    assert len(trial.frames) == 4
    assert [f.index for f in trial.frames] == [0, 1, 2, 3]
    assert 2 * PERIOD_NS not in [f.t_ns for f in trial.frames]
    assert (
        len(problems) == 1 and "no ego action" in problems[0] and str(2 * PERIOD_NS) in problems[0]
    )


def test_nothing_left_raises():
    rec = make_recording(n_frames=3)
    rec.actions = [Stamped(10 * PERIOD_NS, {"brake": 0.0})]
    with pytest.raises(DataError, match="no synchronised frame left"):
        synchronise(rec, SyncConfig())


def test_camera_frames_when_ego_has_no_lidar():
    rec = make_recording(n_frames=3)
    del rec.lidar["ego"]
    for _i, s in enumerate(rec.images["ego"]):
        s.t_ns += 5_000_000
    trial = synchronise(rec, SyncConfig())
    assert [f.t_ns for f in trial.frames] == [i * PERIOD_NS + 5_000_000 for i in range(3)]
    assert trial.frames[0].agents["ego"].lidar is None


def test_brake_binarised_with_threshold_raw_kept():
    rec = make_recording(n_frames=2)
    rec.actions[0].value["brake"] = 0.4
    rec.actions[1].value["brake"] = 0.7
    trial = synchronise(rec, SyncConfig(brake_threshold=0.5))
    assert [f.action["brake"] for f in trial.frames] == [0, 1]
    assert [f.action["brake_raw"] for f in trial.frames] == [0.4, 0.7]
    trial = synchronise(rec, SyncConfig(brake_threshold=0.3))
    assert [f.action["brake"] for f in trial.frames] == [1, 1]


def test_downsample_deterministic_budget_and_order():
    pts = make_points(1, 1000)
    a, b = downsample(pts, 100, "x/ego/1"), downsample(pts, 100, "x/ego/1")
    assert a.shape == (100, 4) and a.dtype == np.float32 and np.array_equal(a, b)
    idx = [int(np.flatnonzero((pts == row).all(axis=1))[0]) for row in a]
    assert idx == sorted(idx)  # recorded order kept
    assert not np.array_equal(a, downsample(pts, 100, "x/ego/2"))
    assert downsample(pts[:50], 100, "s") is not None and len(downsample(pts[:50], 100, "s")) == 50


def test_sync_applies_lidar_budget():
    rec = make_recording(n_frames=3, n_points=500)
    trial = synchronise(rec, SyncConfig(max_points=128))
    clouds = [af.lidar for f in trial.frames for af in f.agents.values()]
    assert len(clouds) == 3 * 2 and all(len(c) == 128 for c in clouds)  # 3 frames, ego + cav1


def test_speed_from_poses_when_no_speed_stream():
    rec = make_recording(n_frames=4)
    del rec.speeds["cav1"]
    trial = synchronise(rec, SyncConfig())
    assert trial.frames[1].agents["cav1"].speed == pytest.approx(5.0)


@pytest.mark.parametrize(
    "breakage, message",
    [
        (lambda r: r.lidar["cav1"][1].value.__setitem__((3, 0), np.nan), "NaN or infinite"),
        (lambda r: r.lidar["ego"][0].value.__setitem__((0, 2), np.inf), "NaN or infinite"),
        (lambda r: setattr(r.lidar["ego"][2], "t_ns", 0), "time goes backwards"),
        (lambda r: setattr(r.lidar["ego"][2], "t_ns", r.lidar["ego"][1].t_ns), "share the time"),
        (lambda r: r.poses.pop("ego"), "missing ego stream: pose"),
        (lambda r: setattr(r, "actions", []), "missing ego stream: action"),
        (lambda r: (r.lidar.pop("ego"), r.images.pop("ego")), "missing ego stream: sensor"),
        (lambda r: r.poses.pop("cav1"), "collaborator cav1 has sensor data but no pose"),
        (lambda r: setattr(r.images["cav1"][0], "value", make_jpeg(3)[:-200]), "corrupt JPEG"),
        (
            lambda r: setattr(r.images["cav1"][0], "value", b"\xff\xd8" + bytes(300) + b"\xff\xd9"),
            "corrupt JPEG",
        ),
        (lambda r: setattr(r.images["ego"][0], "value", make_jpeg(3, 64, 48)), "not 32x24"),
        (lambda r: r.poses["ego"][0].value.__setitem__((0, 3), np.nan), "not a finite 4x4"),
        (lambda r: r.lidar.__setitem__("truck", r.lidar["cav1"]), "unknown agent name"),
        (lambda r: object.__setattr__(r.info, "trial_id", "bad.id"), "bad trial_id"),
        (lambda r: object.__setattr__(r.info, "scenario", "over/taking"), "bad scenario"),
    ],
)
def test_validate_rejects(breakage, message):
    rec = make_recording(n_frames=3)
    validate_recording(rec)
    breakage(rec)
    with pytest.raises(DataError, match=message) as e:
        validate_recording(rec)
    assert e.value.path == rec.path


def test_ego_frames_keep_every_agent_stream_time():
    trial = synchronise(make_recording(n_frames=2), SyncConfig())
    assert set(trial.frames[0].agents[schema.EGO].t_ns) == {"pose", "rgb", "lidar"}


def test_source_label_kept_when_source_gave_raw_and_label():
    rec = make_recording(n_frames=2)
    rec.actions[0].value.update(brake=1, brake_raw=0.3)  # e.g. a topic map's threshold of 0.25
    rec.actions[1].value.update(brake=0, brake_raw=0.6)
    trial = synchronise(rec, SyncConfig(brake_threshold=0.5))
    assert [(f.action["brake"], f.action["brake_raw"]) for f in trial.frames] == [
        (1, 0.3),
        (0, 0.6),
    ]


def test_trial_records_the_comm_range_it_was_cut_to():
    assert (
        synchronise(make_recording(n_frames=2), SyncConfig(comm_range_m=80.0)).info.comm_range_m
        == 80.0
    )
