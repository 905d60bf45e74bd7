"""The shared numeric validator (mmcd_data/recording/validate.py): every number that reaches the
dataset is finite and in range, whichever adapter read it; quaternions are refused far from unit
norm."""

import numpy as np
import pytest
from support.synthetic_trial import CAM, make_recording

from mmcd_data.errors import DataError
from mmcd_data.recording.validate import (
    QUATERNION_NORMALISE_TOL,
    unit_quaternion,
    validate_recording,
)
from mmcd_data.trial import CameraIntrinsics, Stamped


def _rotate_bad(r):
    r.lidar_mounts["cav1"] = r.lidar_mounts["cav1"] @ np.diag([2.0, 1.0, 1.0, 1.0])


@pytest.mark.parametrize(
    "breakage, message",
    [
        (
            lambda r: r.actions[1].value.update(throttle=float("nan")),
            "ego action message 1 (t=100000000 ns): throttle: nan is not finite",
        ),
        (lambda r: r.actions[0].value.update(steer=-1.5), "steer: -1.5 is outside [-1.0, 1.0]"),
        (lambda r: r.actions[2].value.update(brake_raw=None), "brake_raw: None is not a number"),
        (lambda r: r.actions[2].value.update(brake=0.5), "brake 0.5 is not 0 or 1"),
        (lambda r: r.actions[0].value.pop("brake"), "has no brake value"),
        (
            lambda r: r.speeds["cav1"][1].__setattr__("value", float("inf")),
            "speed of cav1 message 1",
        ),
        (lambda r: r.speeds["ego"][0].__setattr__("value", 400.0), "outside [-100.0, 100.0]"),
        (
            lambda r: r.lidar_mounts["ego"].__setitem__((2, 3), np.nan),
            "LiDAR mount of ego: not a finite 4x4",
        ),
        (_rotate_bad, "LiDAR mount of cav1: rotation part is not a rotation"),
        (
            lambda r: r.poses["cav1"][2].value.__setitem__((0, 0), 3.0),
            "pose of cav1 message 2: rotation part",
        ),
        (
            lambda r: r.cameras.__setitem__(
                "ego", CameraIntrinsics(32, 24, float("nan"), 20.0, 16.0, 12.0)
            ),
            "fx: nan",
        ),
        (
            lambda r: r.cameras.__setitem__(
                "cav1", CameraIntrinsics(0, 24, 20.0, 20.0, 16.0, 12.0)
            ),
            "width: 0.0 is outside",
        ),
    ],
)
def test_every_number_is_checked(breakage, message):
    rec = make_recording(n_frames=3)
    validate_recording(rec)
    breakage(rec)
    with pytest.raises(DataError) as e:
        validate_recording(rec)
    assert message in e.value.problem and e.value.path == rec.path


def test_quaternion_tolerance():
    q, off = unit_quaternion((0.0, 0.0, 0.0, 1.0 + 1e-9))
    assert off == 0.0 and np.isclose(np.linalg.norm(q), 1.0)  # rounding: taken as unit, not noted
    q, off = unit_quaternion((0.0, 0.6, 0.0, 0.8 * (1 + 5e-4)))
    assert off == pytest.approx(np.linalg.norm([0.6, 0.8 * (1 + 5e-4)]) - 1) and np.isclose(
        np.linalg.norm(q), 1.0
    )
    for bad in (
        (0.0, 0.0, 0.0, 1.0 + 2 * QUATERNION_NORMALISE_TOL),
        (0.0, 0.0, 0.0, 3.0),
        (np.nan, 0, 0, 1),
        (0, 0, 0, 0),
    ):
        with pytest.raises(ValueError):
            unit_quaternion(bad)


def _depth(rec, agent, shape):
    rec.depth[agent] = [Stamped(s.t_ns, np.full(shape, 5000, np.uint16)) for s in rec.images[agent]]


def test_an_optional_stream_that_does_not_fit_is_left_out_with_a_note():
    """Whichever adapter read it (our own MCAP too): depth of another size than the camera's
    calibration, depth of an agent without a camera, actors whose times go backwards are left
    out, each with a note naming the topic and file; the required streams are untouched."""
    rec = make_recording(n_frames=3)
    _depth(rec, "ego", (CAM.height, CAM.width))  # fits: kept
    _depth(rec, "cav1", (CAM.height // 2, CAM.width // 2))
    rec.actors = [Stamped(t, {"hazard": None, "actors": []}) for t in (200, 100, 300)]
    validate_recording(rec)
    assert list(rec.depth) == ["ego"] and rec.actors == []
    assert len(rec.images["cav1"]) == len(rec.lidar["cav1"]) == 3
    assert rec.notes == {
        "cav1_depth_left_out": (
            f"cav1 depth left out: /cav1/camera/front/depth in {rec.path}: message 0 (t=0 ns): "
            f"depth is {CAM.width // 2}x{CAM.height // 2}, not {CAM.width}x{CAM.height} as the "
            "camera calibration says (depth must be registered to the camera) (trial kept: cav1 "
            "depth is optional)"
        ),
        "actors_left_out": (
            f"ground-truth actors left out: /ground_truth/actors in {rec.path}: time goes "
            "backwards in ground-truth actors at message 1: 100 ns after 200 ns (trial kept: "
            "ground-truth actors is optional)"
        ),
    }
    camera_less = make_recording(n_frames=3)
    _depth(camera_less, "cav1", (CAM.height, CAM.width))
    del camera_less.images["cav1"]
    validate_recording(camera_less)
    assert camera_less.depth == {}
    assert "cav1 has no camera images to register it to" in camera_less.notes["cav1_depth_left_out"]


def test_a_required_stream_that_does_not_fit_still_refuses():
    rec = make_recording(n_frames=3)
    _depth(rec, "cav1", (CAM.height // 2, CAM.width // 2))  # would be a note
    rec.lidar["ego"][1] = Stamped(rec.lidar["ego"][1].t_ns, np.full((4, 4), np.nan, np.float32))
    with pytest.raises(DataError, match="/ego/lidar message 1 .*: 4 of 4 points are NaN"):
        validate_recording(rec)
