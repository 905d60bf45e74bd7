"""Object graphs of the STG baseline (mmcd_model/families/object_graph.py): a synthetic scene with
known boxes gives the right nodes, edges and ego-frame positions; PS is the serialized message's
length."""

from __future__ import annotations

import numpy as np
import pytest

from mmcd_data.sim.sensors import OPTICAL_TO_BODY, CameraSpec, mount, pose_matrix
from mmcd_model.families import object_graph as og

CAMERA = CameraSpec(width=192, height=128, hfov_deg=90.0)
CAMERA_DICT = {
    "width": 192,
    "height": 128,
    "fx": CAMERA.intrinsics().fx,
    "fy": CAMERA.intrinsics().fy,
    "cx": 96.0,
    "cy": 64.0,
}
CAMERA_MOUNT = mount(OPTICAL_TO_BODY, (0.0, 0.0, 1.5))
EXACT = og.GraphSpec(
    window=2, pixel_stride=1, position_noise_m=0.0, size_noise_m=0.0, yaw_noise_rad=0.0
)


def box(i, x, y, size=(4.0, 2.0, 1.5), cls="car"):
    return {
        "id": i,
        "class": cls,
        "center": [x, y, size[2] / 2],
        "size": list(size),
        "yaw": 0.0,
        "velocity": [0.0, 0.0, 0.0],
    }


def render(pose, boxes):
    """Depth (mm) of a pinhole camera at `pose` · CAMERA_MOUNT: ray against the boxes (slabs) and
    the ground."""
    world = pose @ CAMERA_MOUNT
    dirs = CAMERA.directions().astype(np.float64)
    d = dirs @ world[:3, :3].T
    o = world[:3, 3]
    t = np.where(d[:, 2] < -1e-9, -o[2] / np.where(d[:, 2] < -1e-9, d[:, 2], -1), np.inf)
    for b in boxes:
        lo = np.array(b["center"]) - np.array(b["size"]) / 2
        hi = np.array(b["center"]) + np.array(b["size"]) / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - o) / d, (hi - o) / d
        near, far = np.nanmax(np.minimum(t1, t2), 1), np.nanmin(np.maximum(t1, t2), 1)
        hit = (far >= near) & (near > 0)
        t = np.where(hit & (near < t), near, t)
    z = np.where(np.isfinite(t), t * dirs[:, 2] * 1000, 0)
    return np.rint(z).astype(np.uint16).reshape(CAMERA.height, CAMERA.width)


def view(pose, boxes, own=None):
    return og.View(pose, CAMERA_MOUNT, CAMERA_DICT, render(pose, boxes))


EGO = np.eye(4)
OWN = box(0, 0.0, 0.0)  # the ego's own body, around its base_link origin
A = box(1, 10.0, 0.0, size=(4.0, 2.0, 3.0), cls="truck")
B = box(2, 20.0, 4.0)
HIDDEN = box(3, 17.0, 0.0)  # behind the truck A: no depth pixel agrees with it


def ego_detections(a_shift=0.0):
    a = {**A, "center": [A["center"][0] + a_shift, 0.0, 1.5]}
    boxes = [OWN, a, B, HIDDEN]
    return og.detect(view(EGO, [a, B, HIDDEN]), boxes, EXACT, np.random.default_rng(0))


def test_detection_keeps_visible_actors_only_nearest_first():
    dets = ego_detections()
    assert [d.track for d in dets] == [1, 2]  # not its own body, not the hidden car
    a, b = dets
    assert a.cls == og.CLASS_CODES["truck"] and np.allclose(a.size, A["size"])
    assert (
        a.position[0] == pytest.approx(8.0, abs=0.05) and abs(a.position[1]) < 0.3
    )  # the truck's near face
    assert 18.0 <= b.position[0] <= 20.0 and 3.0 <= b.position[1] <= 5.0


def test_graph_nodes_edges_velocity_and_message():
    g = og.vehicle_graph("ego", [ego_detections(), ego_detections(a_shift=1.0)], EGO, 10.0, EXACT)
    assert g.nodes["track"].tolist() == [1, 2, 1, 2] and g.nodes["frame"].tolist() == [-1, -1, 0, 0]
    edges = {(int(e["src"]), int(e["dst"]), int(e["type"])) for e in g.edges}
    assert edges == {
        (0, 1, og.SPATIAL),
        (2, 3, og.SPATIAL),
        (0, 2, og.TEMPORAL),
        (1, 3, og.TEMPORAL),
    }
    assert g.nodes["velocity"][2].astype(float) == pytest.approx(
        [10.0, 0.0], abs=0.3
    )  # 1 m in 0.1 s (surface centroid: pixel steps)
    assert g.nodes["velocity"][0].tolist() == [0.0, 0.0]  # a track's first frame
    data = og.serialize(g)
    assert (
        len(data) == og.HEADER.size + 4 * og.NODE_DTYPE.itemsize + 4 * og.EDGE_DTYPE.itemsize == 134
    )
    assert og.deserialize(data) == g
    with pytest.raises(ValueError, match="header says"):
        og.deserialize(data[:-1])


def test_noise_is_seeded_and_stated():
    spec = og.GraphSpec(window=1)
    boxes = [OWN, A, B]
    v = view(EGO, [A, B])
    one = og.detect(v, boxes, spec, og.noise_rng("t", 3, "ego"))
    two = og.detect(v, boxes, spec, og.noise_rng("t", 3, "ego"))
    exact = og.detect(v, boxes, EXACT, og.noise_rng("t", 3, "ego"))
    assert np.array_equal(one[0].position, two[0].position)
    assert 0 < np.linalg.norm(one[0].position - exact[0].position) < 1.0


def test_collaborator_graph_merges_into_the_ego_frame():
    ego_pose = pose_matrix(100.0, 50.0, 0.0)  # the ego somewhere in the world, facing +x

    def shift(b):
        return {
            **b,
            "center": [b["center"][0] + 100.0, b["center"][1] + 50.0, b["center"][2]],
        }

    world = [shift(b) for b in (OWN, A, B)]
    cav_pose = pose_matrix(130.0, 54.0, np.pi)  # ahead of both, facing the ego
    cav_own = {**box(9, 130.0, 54.0)}
    boxes = world + [cav_own]
    ego_g = og.vehicle_graph(
        "ego",
        [og.detect(view(ego_pose, world[1:] + [cav_own]), boxes, EXACT, np.random.default_rng(0))],
        ego_pose,
        10.0,
        og.GraphSpec(window=1),
    )
    cav_dets = og.detect(view(cav_pose, world[1:]), boxes, EXACT, np.random.default_rng(0))
    cav_g = og.deserialize(
        og.serialize(og.vehicle_graph("cav1", [cav_dets], cav_pose, 10.0, og.GraphSpec(window=1)))
    )
    merged = og.merge([ego_g, cav_g], ego_pose, radius=30.0)
    cav_nodes = merged.owner == og.AGENT_CODES["cav1"]
    # cav1 sees car B's far face (x = 22 in the ego frame), at its lateral offset 4 m
    got = {int(t): p for t, p in zip(cav_g.nodes["track"], merged.position[cav_nodes])}
    assert got[2][0] == pytest.approx(22.0, abs=0.1) and got[2][1] == pytest.approx(4.0, abs=0.6)
    # headings come back relative to the ego's: every box has world yaw 0, as the ego has
    assert np.abs(merged.yaw[cav_nodes]).max() < 1e-2
    ego_nodes = np.flatnonzero(merged.owner == 0)
    cross = [
        (i, j)
        for (i, j), t in zip(merged.edges, merged.edge_type)
        if merged.owner[i] != merged.owner[j]
    ]
    assert cross and all(
        t == og.SPATIAL
        for (i, j), t in zip(merged.edges, merged.edge_type)
        if merged.owner[i] != merged.owner[j]
    )
    assert len(ego_nodes) == 2 and merged.position[ego_nodes[0]][0] == pytest.approx(8.0, abs=0.05)
