"""`mmcd-data show TRIAL.mcap --out sheet.png [--frame N]`: a contact sheet of one frame.

Top: every agent's camera image at the frame, with the hazard actor's ground-truth box
(`/ground_truth/actors`) projected into it where that camera sees the hazard (recorded pixels on
it, or without counts, any box corner in the image). Bottom left: a bird's-eye view of all agents'
LiDAR points moved into the ego frame (pose · mount · point, docs/data-contract.md), coloured per
agent, with each agent's position and heading, the hazard's box (or its position when the
recording carries only `hazard["position"]`, world x, y, z) and the per-agent hazard hit counts.
Bottom right: the brake timeline of the whole trial (label, raw value, TTC when recorded) with the
frame marked.
Default frame: the first brake frame, else the middle one.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import cv2
import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mmcd_data import schema  # noqa: E402
from mmcd_data.dataset.samples import hazard_box  # noqa: E402
from mmcd_data.dataset.view_targets import box_corners, project  # noqa: E402,F401 (the one projection)
from mmcd_data.errors import DataError, UserError  # noqa: E402
from mmcd_data.geometry.quaternion import yaw_of  # noqa: E402
from mmcd_data.io.atomic import write_bytes  # noqa: E402
from mmcd_data.mcap.trial_io import read_recording  # noqa: E402
from mmcd_data.trial import Recording, Stamped  # noqa: E402

SHEET_INCHES = (16.0, 10.0)
SHEET_DPI = 100
SHEET_SIZE_PX = (
    int(SHEET_INCHES[0] * SHEET_DPI),
    int(SHEET_INCHES[1] * SHEET_DPI),
)  # (width, height)
BEV_RANGE_M = 60.0
AGENT_COLOURS = {
    "ego": "#1f77b4",
    "cav1": "#2ca02c",
    "cav2": "#9467bd",
    "cav3": "#8c564b",
    "cav4": "#e377c2",
    "uav1": "#ff7f0e",
    "uav2": "#17becf",
}


@dataclass(frozen=True)
class ShowConfig:
    trial: str
    out: str
    frame: int | None = None


def frame_times(rec: Recording) -> np.ndarray:
    """The ego reference times the frames are numbered by (LiDAR, else camera)."""
    stream = (
        rec.lidar.get(schema.EGO) or rec.images.get(schema.EGO) or rec.poses.get(schema.EGO) or []
    )
    return np.array([s.t_ns for s in stream], dtype=np.int64)


def nearest(stream: list[Stamped] | None, t: int) -> Stamped | None:
    if not stream:
        return None
    return min(stream, key=lambda s: abs(s.t_ns - t))


def default_frame(rec: Recording, times: np.ndarray) -> int:
    for i, t in enumerate(times):
        action = nearest(rec.actions, int(t))
        if action is not None and int(action.value.get("brake", 0)) == 1:
            return i
    return len(times) // 2


def _draw_camera(
    ax, rec: Recording, agent: str, t: int, box: dict | None = None, sees: bool | None = None
) -> None:
    img = nearest(rec.images.get(agent), t)
    ax.set_axis_off()
    ax.set_title(agent, color=AGENT_COLOURS.get(agent, "k"), fontsize=12, fontweight="bold")
    if img is None:
        ax.text(0.5, 0.5, "no camera", ha="center", va="center", transform=ax.transAxes)
        return
    bgr = cv2.imdecode(np.frombuffer(img.value, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        ax.text(0.5, 0.5, "undecodable JPEG", ha="center", va="center", transform=ax.transAxes)
        return
    ax.imshow(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    pose, cam = nearest(rec.poses.get(agent), t), rec.cameras.get(agent)
    if box is None or pose is None or cam is None or sees is False:
        return
    mount = rec.camera_mounts.get(agent, np.eye(4))
    uv, front = project(box_corners(box), pose.value @ mount, cam.matrix())
    inside = (
        front & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    )
    if not inside.any() and not sees:
        return
    for a, b in BOX_EDGES:
        if front[a] and front[b]:
            ax.plot(uv[[a, b], 0], uv[[a, b], 1], color="red", lw=1.5)
    ax.set_xlim(0, cam.width)
    ax.set_ylim(cam.height, 0)


# The 12 edges of a box over corners numbered by bits (0: +x, 1: +y, 2: +z), see box_corners.
BOX_EDGES = [(a, a | bit) for a in range(8) for bit in (1, 2, 4) if not a & bit]


def _to_ego(world_from_x: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    return np.linalg.inv(ego_pose) @ world_from_x


def _bev_xy(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ego x (forward) up the page, ego y (left) to the left: plot (−y, x)."""
    return -points[:, 1], points[:, 0]


def _draw_bev(ax, rec: Recording, t: int, hazard: dict | None, box: dict | None = None) -> None:
    ego_pose = nearest(rec.poses.get(schema.EGO), t)
    ax.set_title("bird's-eye view, ego frame (x forward up, y left), metres")
    ax.set_aspect("equal")
    ax.set_facecolor("#f4f4f4")
    if ego_pose is None:
        ax.text(0.5, 0.5, "no ego pose", ha="center", va="center", transform=ax.transAxes)
        return
    _fit_view(ax, rec, t, ego_pose.value)
    counts = (hazard or {}).get("agents", {})
    for agent in rec.agents:
        pose = nearest(rec.poses.get(agent), t)
        if pose is None:
            continue
        colour = AGENT_COLOURS.get(agent, "k")
        base_in_ego = _to_ego(pose.value, ego_pose.value)
        scan = nearest(rec.lidar.get(agent), t)
        if scan is not None and len(scan.value):
            mount = rec.lidar_mounts.get(agent, np.eye(4))
            xyz1 = np.column_stack([scan.value[:, :3].astype(np.float64), np.ones(len(scan.value))])
            pts = (base_in_ego @ mount @ xyz1.T).T
            px, py = _bev_xy(pts)
            ax.scatter(px, py, s=0.3, c=colour, alpha=0.5, linewidths=0)
        label = agent
        if agent in counts:
            label += (
                f" (hazard: {counts[agent].get('lidar_returns', 0)} pts, "
                f"{counts[agent].get('pixels', 0)} px)"
            )
        _draw_agent(ax, base_in_ego, colour, label)
    if box is not None:
        _draw_box(ax, box, ego_pose.value)
    else:
        _draw_hazard(ax, hazard, ego_pose.value)
    ax.legend(loc="upper right", fontsize=8, markerscale=0.6)


def _fit_view(ax, rec: Recording, t: int, ego_pose: np.ndarray) -> None:
    """A square view holding the default window ahead of the ego and every agent (15 m margin)."""
    xs, ys = [-BEV_RANGE_M, BEV_RANGE_M], [-BEV_RANGE_M / 2, BEV_RANGE_M * 1.5]
    for agent in rec.agents:
        pose = nearest(rec.poses.get(agent), t)
        if pose is not None:
            x, y = _bev_xy(_to_ego(pose.value, ego_pose)[None, :3, 3])
            xs += [float(x[0]) - 15, float(x[0]) + 15]
            ys += [float(y[0]) - 15, float(y[0]) + 15]
    half = max(max(xs) - min(xs), max(ys) - min(ys)) / 2
    cx, cy = (max(xs) + min(xs)) / 2, (max(ys) + min(ys)) / 2
    ax.set_xlim(cx - half, cx + half)
    ax.set_ylim(cy - half, cy + half)


def _draw_agent(ax, base_in_ego: np.ndarray, colour: str, label: str) -> None:
    x, y = _bev_xy(base_in_ego[None, :3, 3])
    heading = yaw_of(base_in_ego)
    dx, dy = -np.sin(heading) * 4.0, np.cos(heading) * 4.0  # a 4 m arrow along the heading
    ax.plot(x, y, "o", color=colour, markersize=7, markeredgecolor="k", label=label)
    ax.arrow(float(x[0]), float(y[0]), dx, dy, width=0.6, color=colour, length_includes_head=True)


def _draw_hazard(ax, hazard: dict | None, ego_pose: np.ndarray) -> None:
    if not hazard or "position" not in hazard:
        return
    world = np.append(np.asarray(hazard["position"], dtype=np.float64)[:3], 1.0)
    p = np.linalg.inv(ego_pose) @ world
    x, y = _bev_xy(p[None, :3])
    ax.plot(
        x,
        y,
        "o",
        markersize=22,
        markerfacecolor="none",
        markeredgecolor="red",
        markeredgewidth=2.5,
        label=f"hazard {hazard.get('actor', '')}",
    )


def _draw_box(ax, box: dict, ego_pose: np.ndarray) -> None:
    """The hazard's footprint (the box's bottom face) in the ego frame, outlined in red."""
    corners = box_corners(box)[[0, 1, 3, 2, 0]]  # bottom face, in order around it
    p = (np.linalg.inv(ego_pose) @ np.column_stack([corners, np.ones(5)]).T).T
    x, y = _bev_xy(p)
    ax.plot(x, y, color="red", lw=2.5, label=f"hazard {box['id']} ({box['class']})")


def _gaps(values: list) -> list[float]:
    """A series to plot, NaN (a gap in the line) where a frame has no value."""
    return [np.nan if v is None else float(v) for v in values]


def _draw_timeline(ax, rec: Recording, times: np.ndarray, frame: int) -> None:
    idx = np.arange(len(times))
    actions = [nearest(rec.actions, int(t)) for t in times]
    brake = [int(a.value.get("brake", 0)) if a else 0 for a in actions]
    raw = [a.value.get("brake_raw") if a else None for a in actions]
    ax.step(idx, brake, where="mid", color="crimson", label="brake label")
    if any(r is not None for r in raw):
        ax.plot(idx, _gaps(raw), color="orange", lw=1, label="brake raw")
    ax.set_ylim(-0.05, 1.15)
    ax.set_xlabel("frame")
    ax.set_ylabel("brake")
    ax.axvline(frame, color="k", ls="--", lw=1)
    ttc = [a.value.get("ttc_s") if a else None for a in actions]
    if any(v is not None for v in ttc):
        ax2 = ax.twinx()
        ax2.plot(idx, _gaps(ttc), color="steelblue", lw=1, label="TTC (s)")
        ax2.set_ylabel("TTC (s)")
        ax2.legend(loc="upper right", fontsize=8)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"brake timeline: {sum(brake)} of {len(brake)} frames brake")


def render_sheet(rec: Recording, frame: int | None = None) -> bytes:
    """PNG bytes of the contact sheet, SHEET_SIZE_PX in size."""
    times = frame_times(rec)
    if len(times) == 0:
        raise DataError(rec.path, "no ego stream to number frames by")
    frame = default_frame(rec, times) if frame is None else frame
    if not 0 <= frame < len(times):
        raise UserError(f"{rec.path}: frame {frame} out of range 0..{len(times) - 1}")
    t = int(times[frame])
    agents = rec.agents
    fig = plt.figure(figsize=SHEET_INCHES, dpi=SHEET_DPI, layout="constrained")
    grid = fig.add_gridspec(2, max(len(agents), 2), height_ratios=(1, 2.2))
    hazard = nearest(rec.hazard, t)
    hazard = hazard.value if hazard else None
    actors = nearest(rec.actors, t)
    box = hazard_box(actors.value) if actors else None
    counts = (hazard or {}).get("agents", {})
    for col, agent in enumerate(agents):
        sees = int(counts[agent].get("pixels", 0)) > 0 if agent in counts else None
        _draw_camera(fig.add_subplot(grid[0, col]), rec, agent, t, box, sees)
    half = max(len(agents), 2) // 2
    _draw_bev(fig.add_subplot(grid[1, :half]), rec, t, hazard, box)
    _draw_timeline(fig.add_subplot(grid[1, half:]), rec, times, frame)
    fig.suptitle(
        f"{rec.info.trial_id} ({rec.info.scenario}, {rec.info.source}) — frame {frame} of "
        f"{len(times)}, t = {t / 1e9:.3f} s",
        fontsize=14,
    )
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=SHEET_DPI)
    plt.close(fig)
    return buf.getvalue()


def run(cfg: ShowConfig) -> str:
    """Render the sheet of `cfg.trial` to `cfg.out` (atomic); returns the output path."""
    png = render_sheet(read_recording(cfg.trial), cfg.frame)
    write_bytes(cfg.out, png)
    return cfg.out
