"""A depth image registered to a camera by reprojection (docs/data-contract.md §2.3): the contract's
depth channel is the camera's own (its mount and intrinsics, §2.1), so a depth camera with its own
calibration and mount is moved onto the camera's pixels before it becomes that channel.

Each depth pixel with a return is back-projected with the depth camera's intrinsics at its
optical-axis depth (REP 118), moved through the two mounts (depth optical frame → base_link →
camera optical frame) and projected into the camera; where several land on one camera pixel the
nearest is kept (the surface the camera sees), and a camera pixel that none lands on stays 0, the
contract's "no return". Pixel (u, v) spans [u, u+1) × [v, v+1) with its centre at u + 0.5, as the
generator casts its rays (mmcd_data/sim/sensors.py) and the STG detector back-projects them
(mmcd_model/families/object_graph.py).

A depth camera coarser than the camera (80 × 60 beside 160 × 120) would leave three of every four
camera pixels empty if each depth pixel landed on one point, so each depth pixel is splatted over
its footprint: its four corners, at its depth, are projected, and it covers the camera pixels whose
centres fall inside the projected rectangle (at least the one under its centre). For equal
intrinsics and mounts the footprint is the pixel itself, so registration is the identity.
"""

from __future__ import annotations

import numpy as np

from mmcd_data import schema
from mmcd_data.trial import CameraIntrinsics

# A footprint wider than this many camera pixels (a depth pixel a few centimetres from a camera
# far from the depth camera) is cut to it: such a pixel is a grazing or near-field return, and
# splatting it over half the image would hide what the other depth pixels say is nearer.
MAX_FOOTPRINT_PX = 16
_MAX_MM = int(np.iinfo(np.uint16).max)


def same_geometry(
    a: CameraIntrinsics, b: CameraIntrinsics, mount_a: np.ndarray, mount_b: np.ndarray, tol: float
) -> bool:
    """Whether two cameras see the same pixels: the same size and intrinsics, mounts within `tol`
    (metres, or rotation-matrix entries)."""
    size = (a.width, a.height) == (b.width, b.height)
    k = np.allclose(a.matrix(), b.matrix(), rtol=0.0, atol=1e-9)
    return size and k and float(np.abs(np.asarray(mount_a) - np.asarray(mount_b)).max()) <= tol


def register_depth(
    depth_mm: np.ndarray,
    depth_camera: CameraIntrinsics,
    depth_mount: np.ndarray,
    camera: CameraIntrinsics,
    camera_mount: np.ndarray,
) -> np.ndarray:
    """(h, w) uint16 mm depth of `depth_camera` (optical frame → base_link by `depth_mount`) →
    (camera.height, camera.width) uint16 mm along the camera's optical axis, 0 = no return."""
    h, w = depth_mm.shape
    if (w, h) != (depth_camera.width, depth_camera.height):
        raise ValueError(
            f"depth image is {w}x{h}, its calibration says "
            f"{depth_camera.width}x{depth_camera.height}"
        )
    out = np.zeros((camera.height, camera.width), dtype=schema.DEPTH_DTYPE)
    v, u = np.nonzero(depth_mm)
    if not len(u):
        return out
    z = depth_mm[v, u].astype(np.float64) / schema.DEPTH_MM_PER_M
    # depth optical frame → camera optical frame, through base_link
    rel = np.linalg.inv(np.asarray(camera_mount, np.float64)) @ np.asarray(depth_mount, np.float64)
    kd, kc = depth_camera.matrix(), camera.matrix()

    def project(du: float, dv: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera-pixel x, y and camera depth of the point at (u + du, v + dv) of each pixel."""
        x = (u + du - kd[0, 2]) / kd[0, 0] * z
        y = (v + dv - kd[1, 2]) / kd[1, 1] * z
        p = np.column_stack([x, y, z]) @ rel[:3, :3].T + rel[:3, 3]  # (N, 3) camera optical
        with np.errstate(divide="ignore", invalid="ignore"):
            return (
                kc[0, 0] * p[:, 0] / p[:, 2] + kc[0, 2],
                kc[1, 1] * p[:, 1] / p[:, 2] + kc[1, 2],
                p[:, 2],
            )

    px, py, zc = project(0.5, 0.5)
    corners = [project(du, dv) for du in (0.0, 1.0) for dv in (0.0, 1.0)]
    ok = (zc > 0) & np.all([c[2] > 0 for c in corners], axis=0)
    xs, ys = np.array([c[0] for c in corners]), np.array([c[1] for c in corners])
    # camera pixels whose centres (i + 0.5) lie in [min, max) of the projected corners
    i0, i1 = np.ceil(xs.min(0) - 0.5), np.ceil(xs.max(0) - 0.5) - 1
    j0, j1 = np.ceil(ys.min(0) - 0.5), np.ceil(ys.max(0) - 0.5) - 1
    ok &= np.isfinite(i0 + i1 + j0 + j1)
    mm = np.rint(zc * schema.DEPTH_MM_PER_M)
    ok &= (mm > 0) & (mm <= _MAX_MM)
    px, py, mm = px[ok], py[ok], mm[ok]
    i0, i1, j0, j1 = i0[ok], i1[ok], j0[ok], j1[ok]
    # a footprint holding no pixel centre (a depth pixel finer than the camera's) covers the one
    # pixel under its centre
    thin_x, thin_y = i1 < i0, j1 < j0
    i0[thin_x] = i1[thin_x] = np.floor(px[thin_x])
    j0[thin_y] = j1[thin_y] = np.floor(py[thin_y])
    i1 = np.minimum(i1, i0 + MAX_FOOTPRINT_PX - 1)
    j1 = np.minimum(j1, j0 + MAX_FOOTPRINT_PX - 1)
    span_x = int((i1 - i0).max(initial=-1)) + 1
    span_y = int((j1 - j0).max(initial=-1)) + 1
    flat, value = [], []
    for dy in range(span_y):
        for dx in range(span_x):
            ii, jj = i0 + dx, j0 + dy
            keep = (ii <= i1) & (jj <= j1) & (ii >= 0) & (jj >= 0)
            keep &= (ii < camera.width) & (jj < camera.height)
            flat.append(jj[keep].astype(np.int64) * camera.width + ii[keep].astype(np.int64))
            value.append(mm[keep])
    if not flat:
        return out
    idx, val = np.concatenate(flat), np.concatenate(value)
    # the nearest per camera pixel: sorted by pixel, then depth, the first of each pixel
    order = np.lexsort((val, idx))
    idx, val = idx[order], val[order]
    first = np.ones(len(idx), dtype=bool)
    first[1:] = idx[1:] != idx[:-1]
    out.reshape(-1)[idx[first]] = val[first].astype(schema.DEPTH_DTYPE)
    return out
