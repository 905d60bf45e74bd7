"""Does collaboration carry the answer? Visibility goals and brake shares from recorded hit counts.

Reads what the generator records per frame (`/ground_truth/hazard_visibility`: per agent, LiDAR
returns and camera pixels on the hazard actor; `/ego/action`: the brake label) and measures, per
scenario, over the brake frames of accident-prone trials (docs/generator.md, "Witnesses"):

- `witness`: share where some collaborator has ≥ WITNESS_RETURNS LiDAR returns **and**
  ≥ WITNESS_PIXELS camera pixels on the hazard (the goal is ≥ 80 %);
- `ego_blind`: share where the ego has ≤ EGO_BLIND_RETURNS returns on it (goal ≥ 70 %);
- `aerial`: share where an aerial collaborator's camera has ≥ WITNESS_PIXELS pixels (aerial
  variants; goal ≥ 80 %);
and the brake share over every frame of every trial (goal 15–40 %).

A trial is accident-prone when it has a scenario threat: a hazard actor outside brake frames
(in a normal trial the hazard actor exists only while braking, as the cause).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from mmcd_data import schema
from mmcd_data.report import markdown as md
from mmcd_data.report.missing import MISSING, format_figure, is_missing

WITNESS_RETURNS = 40
WITNESS_PIXELS = 300
EGO_BLIND_RETURNS = 5
BRAKE_SHARE_GOAL = (0.15, 0.40)
WITNESS_GOAL, EGO_BLIND_GOAL, AERIAL_GOAL = 0.80, 0.70, 0.80


@dataclass(frozen=True)
class TrialFrames:
    """The per-frame records of one trial that visibility needs."""

    scenario: str
    actions: Sequence[Mapping]
    hazards: Sequence[Mapping | None]  # aligned with actions; None where the frame has none

    @property
    def accident_prone(self) -> bool:
        return any(
            h is not None and h.get("actor") is not None and not int(a["brake"])
            for a, h in zip(self.actions, self.hazards)
        )


def _best(counts: Mapping[str, Mapping], prefix: str) -> tuple[int, int, bool]:
    """Most pixels, most returns, and whether one agent has both goals, over agents named
    prefix*."""
    others = [c for a, c in counts.items() if a.startswith(prefix)]
    px = max((int(c.get("pixels", 0)) for c in others), default=0)
    pts = max((int(c.get("lidar_returns", 0)) for c in others), default=0)
    both = any(
        int(c.get("pixels", 0)) >= WITNESS_PIXELS
        and int(c.get("lidar_returns", 0)) >= WITNESS_RETURNS
        for c in others
    )
    return px, pts, both


def scenario_table(trials: Iterable[TrialFrames]) -> list[dict]:
    """One row per scenario (sorted): brake share, and the visibility figures of its brake
    frames."""
    groups: dict[str, list[TrialFrames]] = defaultdict(list)
    for t in trials:
        groups[t.scenario].append(t)
    return [_row(name, group) for name, group in sorted(groups.items())]


def _row(scenario: str, trials: list[TrialFrames]) -> dict:
    frames = sum(len(t.actions) for t in trials)
    brakes = sum(int(a["brake"]) for t in trials for a in t.actions)
    ego_px, ego_pts, px, pts, both, uav_px = [], [], [], [], [], []
    for t in trials:
        if not t.accident_prone:
            continue
        for a, h in zip(t.actions, t.hazards):
            if not int(a["brake"]) or h is None or h.get("actor") is None:
                continue
            counts = h.get("agents") or {}
            ego = counts.get(schema.EGO, {})
            ego_px.append(int(ego.get("pixels", 0)))
            ego_pts.append(int(ego.get("lidar_returns", 0)))
            p, r, b = _best(counts, "cav")
            if any(a.startswith("uav") for a in counts):
                p_u, r_u, b_u = _best(counts, "uav")
                uav_px.append(p_u)
                p, r, b = max(p, p_u), max(r, r_u), b or b_u
            px.append(p), pts.append(r), both.append(b)
    n = len(px)

    def share(values) -> float | None:
        return float(np.mean(values)) if n else None

    return {
        "scenario": scenario,
        "trials": len(trials),
        "accident_trials": sum(t.accident_prone for t in trials),
        "frames": frames,
        "brake_share": brakes / frames if frames else 0.0,
        "brake_frames_judged": n,
        "ego_sees": share(np.add(ego_px, ego_pts) > 0),
        "ego_blind": share(np.less_equal(ego_pts, EGO_BLIND_RETURNS)),
        "collab_median_px": float(np.median(px)) if n else None,
        "collab_median_returns": float(np.median(pts)) if n else None,
        "collab_100px": share(np.greater_equal(px, 100)),
        "witness": share(both),
        "aerial": float(np.mean(np.greater_equal(uav_px, WITNESS_PIXELS))) if uav_px else None,
    }


def goals_met(row: Mapping) -> dict[str, bool]:
    """Which goals the row meets (aerial only where it has an aerial collaborator)."""
    lo, hi = BRAKE_SHARE_GOAL
    out = {
        "brake_share": lo <= row["brake_share"] <= hi,
        "witness": (row["witness"] or 0.0) >= WITNESS_GOAL,
        "ego_blind": (row["ego_blind"] or 0.0) >= EGO_BLIND_GOAL,
    }
    if row.get("aerial") is not None:
        out["aerial"] = row["aerial"] >= AERIAL_GOAL
    return out


def markdown(rows: Sequence[Mapping]) -> str:
    """The table BENCHMARKS.md records."""

    def pct(v):
        return MISSING if is_missing(v) else f"{100 * v:.0f} %"

    head = [
        "scenario", "trials (accident)", "brake share", "brake frames judged", "ego sees hazard",
        "ego ≤ 5 returns", "best collaborator: median px", "median returns", "≥ 100 px",
        "witness (≥ 40 returns & ≥ 300 px)", "UAV ≥ 300 px",
    ]  # fmt: skip
    return md.text(
        head,
        (
            [
                r["scenario"],
                f"{r['trials']} ({r['accident_trials']})",
                f"{100 * r['brake_share']:.1f} %",
                r["brake_frames_judged"],
                pct(r["ego_sees"]),
                pct(r["ego_blind"]),
                format_figure(r["collab_median_px"], ".0f"),
                format_figure(r["collab_median_returns"], ".0f"),
                pct(r["collab_100px"]),
                pct(r["witness"]),
                pct(r["aerial"]),
            ]
            for r in rows
        ),
    )
