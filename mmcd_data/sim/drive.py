"""The ego's drive through one scene, frame by frame: what a frame shows a policy, and one step.

The frame loop of a recorded trial (`simulate.py`) and of a closed-loop episode (`episode.py`)
is the same three moves: sense (what frame i shows: `Drive.observe`, plus the sensors' views
when the policy asks for them), decide (the policy's brake, `policies.py`), move (`Drive.move`:
the traffic advances one period with the ego braking or not). Frame i is at t = i / rate, and a
recording stamps it START_NS + i / rate (`frame_t_ns`).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace

import numpy as np

from mmcd_data.sim.scenarios import Scene
from mmcd_data.sim.traffic import State, Traffic
from mmcd_data.trial import AgentFrame, Frame, Trial

START_NS = 1_000_000_000  # a fixed, non-zero origin: recordings never carry wall-clock time
# The action of a frame not yet decided: a live frame's recording has no label (its brake is what
# the policy is about to decide), so it carries brake 0, which no model reads.
UNDECIDED = {"brake": 0, "brake_raw": 0.0}


def frame_t_ns(index: int, rate_hz: float) -> int:
    """The time a recording stamps frame `index` with."""
    return START_NS + round(index * 1e9 / rate_hz)


@dataclass(frozen=True)
class Observation:
    """What frame `frame` shows a policy.

    The privileged part (the traffic and its state: every actor's route, pose and intent) is
    what the expert reads; `agents` are the sensors' views of every agent within communication
    range (the `AgentFrame`s a recording holds), present only for a policy that declares
    `needs_sensors` (rendering them is most of a frame's cost); `trial`, with them, is the trial
    they belong to without its frames: its id, rate and communication range, and every agent's
    camera intrinsics and sensor mounts, what a recording holds beside the frames; `actors`,
    with them too, every actor's ground-truth box as a recording of the frame lists them
    (`schema.TOPIC_ACTORS`): privileged like the traffic, what the STG baseline's detector
    reads."""

    frame: int
    t_s: float
    scene: Scene
    traffic: Traffic
    state: State
    poses: tuple[np.ndarray, np.ndarray, np.ndarray]  # every actor's x, y, yaw
    accel: float  # the ego's IDM acceleration at this state (before any brake)
    yaw_rate: float  # the ego's, over the last period (0 at the first frame)
    agents: dict[str, AgentFrame] | None = None
    trial: Trial | None = None
    actors: tuple[dict, ...] | None = None

    @property
    def speed(self) -> float:
        return float(self.state.v[self.scene.ego])

    def live_trial(self) -> Trial:
        """This frame as a trial of that one frame: what a recording of it holds before the
        decision, every present agent's view at the frame's recorded time with the trial's
        calibration. The action, the hazard's hit counts and the actors' boxes come with the
        decision, so the frame has none of them and its action is `UNDECIDED`."""
        if self.agents is None or self.trial is None:
            raise ValueError(f"frame {self.frame} was observed without the sensors")
        t_ns = frame_t_ns(self.frame, self.trial.info.rate_hz)
        return replace(self.trial, frames=[Frame(self.frame, t_ns, self.agents, dict(UNDECIDED))])


class Drive:
    """The traffic of one scene and its state, advanced one period per frame."""

    def __init__(self, scene: Scene, rate_hz: float):
        self.scene, self.rate_hz, self.dt = scene, rate_hz, 1.0 / rate_hz
        self.traffic = scene.traffic()
        self.state = self.traffic.initial_state()
        self.frame = 0
        self._prev_yaw: float | None = None
        self._seen: Observation | None = None

    def observe(self) -> Observation:
        """Frame `frame` as a policy sees it without sensors (the same object until `move`)."""
        if self._seen is None:
            traffic, st, e = self.traffic, self.state, self.scene.ego
            x, y, yaw = traffic.poses(st)
            yaw_rate = (
                0.0
                if self._prev_yaw is None
                else float(np.angle(np.exp(1j * (yaw[e] - self._prev_yaw)))) / self.dt
            )
            self._prev_yaw = yaw[e]
            accel = float(traffic.idm(st)[0][e])
            t = self.frame / self.rate_hz
            self._seen = Observation(
                self.frame, t, self.scene, traffic, st, (x, y, yaw), accel, yaw_rate
            )
        return self._seen

    def fork(self) -> Drive:
        """A drive that goes on from this frame on its own: it shares the scene and the traffic
        (whose memo is keyed by a state's values), and the state, which `move` replaces and never
        modifies."""
        return copy.copy(self)

    def move(self, brake: bool) -> None:
        """One period on, the ego braking (`traffic.EGO_BRAKE_DECEL`) or driving by IDM."""
        self.observe()  # the yaw rate needs every frame's yaw, observed or not
        self.state, _ = self.traffic.step(self.state, self.dt, ego_brake=bool(brake))
        self.frame += 1
        self._seen = None
