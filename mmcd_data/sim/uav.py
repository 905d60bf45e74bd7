"""The aerial collaborator: a quadcopter mesh others' sensors see, holding station with drift.

It hovers over the hazard's approach to the conflict zone (scenarios.Hover: 22–30 m up, camera
pitched steeply down) the way a station-keeping multirotor does in light wind: its position wanders
on slow sinusoids of a metre or two and its height by a few decimetres, and its heading sways a few
degrees. The motion is a pure function of the trial's draw and the time, so trials stay
reproducible; the recorded pose, speed and ground-truth velocity all come from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmcd_data.sim.meshes import Mesh, box, concat

BODY = (0.18, 0.18, 0.20)
ROTOR = (0.45, 0.46, 0.48)
SPAN_M = 1.6  # rotor tip to rotor tip: a large survey multirotor


@dataclass(frozen=True)
class Drift:
    """Station-keeping wander: amplitudes (m, m, m, rad), angular frequencies (rad/s), phases."""

    amplitude: tuple[float, float, float, float]
    omega: tuple[float, float, float, float]
    phase: tuple[float, float, float, float]

    @classmethod
    def draw(cls, rng: np.random.Generator) -> Drift:
        amplitude = (
            rng.uniform(0.5, 2.0),
            rng.uniform(0.5, 2.0),
            rng.uniform(0.1, 0.4),
            np.deg2rad(rng.uniform(1, 4)),
        )
        periods = rng.uniform(6.0, 14.0, 4)
        return cls(
            tuple(float(a) for a in amplitude),
            tuple(float(w) for w in 2 * np.pi / periods),
            tuple(float(p) for p in rng.uniform(0, 2 * np.pi, 4)),
        )

    def offset(self, t: float) -> np.ndarray:
        """(dx, dy, dz, dyaw) at time t."""
        return np.array(
            [a * np.sin(w * t + p) for a, w, p in zip(self.amplitude, self.omega, self.phase)]
        )

    def rate(self, t: float) -> np.ndarray:
        """Time derivative of `offset`: the drift's velocity (and yaw rate)."""
        return np.array(
            [a * w * np.cos(w * t + p) for a, w, p in zip(self.amplitude, self.omega, self.phase)]
        )


def uav_mesh() -> Mesh:
    """Body, two crossed arms and four rotor discs (flat boxes), origin at the body centre."""
    half, arm = SPAN_M / 2, 0.05
    parts = [
        box((-0.25, -0.25, -0.12), (0.25, 0.25, 0.12), "body", BODY),
        box((-half + 0.25, -arm, -0.03), (half - 0.25, arm, 0.03), "body", BODY),
        box((-arm, -half + 0.25, -0.03), (arm, half - 0.25, 0.03), "body", BODY),
        box((-0.12, -0.32, -0.25), (0.12, 0.32, -0.12), "pole", ROTOR),
    ]  # battery pod, clear of the sensors
    for cx, cy in ((half - 0.25, 0), (-half + 0.25, 0), (0, half - 0.25), (0, -half + 0.25)):
        parts.append(box((cx - 0.25, cy - 0.25, 0.03), (cx + 0.25, cy + 0.25, 0.06), "pole", ROTOR))
    return concat(parts)
