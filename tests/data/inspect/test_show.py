"""`mmcd-data show`: a contact sheet of the expected size, one-line errors for bad input."""

from __future__ import annotations

from support import REPO
import io

import numpy as np
from PIL import Image
from support.synthetic_trial import make_trial
from typer.testing import CliRunner

from cli.data import app
from mmcd_data.inspect.show import (
    BOX_EDGES,
    SHEET_SIZE_PX,
    ShowConfig,
    box_corners,
    default_frame,
    frame_times,
    project,
    render_sheet,
    run,
)
from mmcd_data.mcap.trial_io import read_recording, write_trial


def test_sheet_renders_at_the_expected_size(tmp_path):
    trial = make_trial(n_frames=4, brake_frames=(2,), hazard=True)
    trial.frames[1].hazard["position"] = [0.0, 0.0, 0.0]
    write_trial(trial, tmp_path / "t.mcap")
    out = run(ShowConfig(str(tmp_path / "t.mcap"), str(tmp_path / "sheet.png")))
    img = Image.open(out)
    assert img.size == SHEET_SIZE_PX
    pixels = np.asarray(img.convert("RGB"))
    assert pixels.std() > 10  # something was drawn
    rec = read_recording(tmp_path / "t.mcap")
    assert default_frame(rec, frame_times(rec)) == 2  # the first brake frame
    assert render_sheet(rec, 1)[:8] == b"\x89PNG\r\n\x1a\n"


def test_default_frame_is_the_middle_without_braking(tmp_path):
    write_trial(make_trial(n_frames=5, brake_frames=(), hazard=True), tmp_path / "t.mcap")
    rec = read_recording(tmp_path / "t.mcap")
    assert default_frame(rec, frame_times(rec)) == 2


def test_cli_writes_the_sheet_and_refuses_bad_input(tmp_path):
    write_trial(make_trial(), tmp_path / "t.mcap")
    runner = CliRunner()
    ok = runner.invoke(
        app, ["show", str(tmp_path / "t.mcap"), "--out", str(tmp_path / "s.png"), "--frame", "0"]
    )
    assert ok.exit_code == 0 and (tmp_path / "s.png").exists()
    for args, needle in (
        ([str(tmp_path / "absent.mcap")], "absent.mcap"),
        ([str(tmp_path / "t.mcap"), "--frame", "9"], "out of range"),
    ):
        res = runner.invoke(app, ["show", *args, "--out", str(tmp_path / "x.png")])
        lines = [ln for ln in res.output.splitlines() if ln.strip()]
        assert (
            res.exit_code == 2
            and len(lines) == 1
            and needle in lines[0]
            and lines[0].startswith("error:")
        )
    assert not (tmp_path / "x.png").exists()


def _red_pixels(png: bytes) -> int:
    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return int(np.sum((rgb[..., 0] > 200) & (rgb[..., 1] < 60) & (rgb[..., 2] < 60)))


def test_hazard_box_is_drawn_where_the_camera_sees_it(tmp_path):
    trial = make_trial(n_frames=2, brake_frames=(0,), hazard=True)
    for f in trial.frames:
        ego = f.agents["ego"].pose
        ahead = (
            ego @ trial.camera_mounts["ego"] @ np.array([0.0, 0.0, 8.0, 1.0])
        )  # 8 m along the optical axis
        f.actors = {
            "hazard": 7,
            "actors": [
                {
                    "id": 7,
                    "class": "car",
                    "center": ahead[:3].tolist(),
                    "size": [4.5, 1.8, 1.5],
                    "yaw": 0.0,
                    "velocity": [0.0, 0.0, 0.0],
                }
            ],
        }
    write_trial(trial, tmp_path / "t.mcap")
    rec = read_recording(tmp_path / "t.mcap")
    with_box = render_sheet(rec, 0)
    rec.actors = []
    assert _red_pixels(with_box) > _red_pixels(render_sheet(rec, 0)) + 100


def test_box_corners_project_around_the_centre():
    box = {"center": [10.0, 0.0, 1.0], "size": [2.0, 2.0, 2.0], "yaw": 0.3}
    corners = box_corners(box)
    assert np.allclose(corners.mean(0), box["center"])
    assert np.allclose(np.linalg.norm(corners - box["center"], axis=1), np.sqrt(3))
    camera = np.eye(4)
    camera[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # optical axis along world +x
    k = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    uv, front = project(np.array([[10.0, 0.0, 0.0], [-5.0, 0.0, 0.0]]), camera, k)
    assert front.tolist() == [True, False] and np.allclose(uv[0], [50, 40])
    assert len(BOX_EDGES) == 12 and all(bin(a ^ b).count("1") == 1 for a, b in BOX_EDGES)


def test_foxglove_layout_names_topics_of_the_profile():
    import json
    from pathlib import Path

    from mmcd_data import schema
    from mmcd_data.mcap import profile as mp

    layout = json.loads(
        (REPO / "manifests" / "foxglove" / "mmcd-trial.json").read_text()
    )
    panels = layout["configById"]

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)  # every panel is placed, none dangles
    agents = (schema.EGO, *schema.GROUND_COLLABORATORS, schema.AERIAL_COLLABORATORS[0])
    images = {p["imageMode"]["imageTopic"] for k, p in panels.items() if k.startswith("Image!")}
    assert images == {schema.topic(schema.TOPIC_CAMERA, a) for a in agents}
    three_d = panels["3D!world"]
    assert three_d["followTf"] == schema.FRAME_WORLD
    assert set(three_d["topics"]) == {schema.topic(schema.TOPIC_LIDAR, a) for a in agents} | {
        schema.TOPIC_SCENE
    }
    plotted = {p["value"] for p in panels["Plot!brake"]["paths"]}
    assert plotted == {f"{schema.TOPIC_ACTION}.{k}" for k in ("brake", "brake_raw", "ttc_s")}
    assert panels["RawMessages!hazard"]["topicPath"] == schema.TOPIC_HAZARD
    for topic in images | set(three_d["topics"]):
        assert mp.parse_topic(topic)[1] is not None, topic
