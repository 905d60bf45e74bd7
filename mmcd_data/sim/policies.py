"""Who decides the ego's brake in the frame loop (`drive.py`): the expert, or any other policy.

A policy sees one `Observation` per frame, in frame order from `reset`, and answers whether the
ego brakes for the next period (True: `traffic.EGO_BRAKE_DECEL` at least; False: the ego drives
by IDM, which still slows it behind a vehicle or a red light). A policy that reads the sensors
(a model) sets `needs_sensors`; the others get no `agents`, so an episode need not render them.
Every policy here is a pure function of the frames it has seen since `reset`: no global random
generator and no clock, so the same trial and policy give the same decisions.
"""

from __future__ import annotations

from collections import deque
from typing import Protocol

from mmcd_data.sim import expert
from mmcd_data.sim.drive import Observation
from mmcd_data.sim.expert import Action

REFERENCE_POLICIES = ("expert", "never-brake", "always-brake")


class Policy(Protocol):
    name: str
    needs_sensors: bool  # whether `decide` reads `Observation.agents`

    def reset(self) -> None:
        """Forget every frame seen: the next `decide` is an episode's first frame."""

    def decide(self, obs: Observation) -> bool:
        """Whether the ego brakes for the period after this frame."""


class Expert:
    """The privileged time-to-collision expert (`expert.py`), the policy every recording is made
    with. Its own last decision is its hysteresis state, and `action` the full action of its last
    decision (what a recording writes)."""

    name = "expert"
    needs_sensors = False

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.action: Action | None = None
        self._braking = False

    def decide(self, obs: Observation) -> bool:
        self.action = expert.decide(obs.traffic, obs.state, obs.accel, obs.yaw_rate, self._braking)
        self._braking = bool(self.action.brake)
        return self._braking


class Constant:
    """The same decision every frame: never brake (the ego drives by IDM alone, blind to crossing
    traffic) or always brake (it stops and stays stopped)."""

    needs_sensors = False

    def __init__(self, brake: bool):
        self.brake = bool(brake)
        self.name = "always-brake" if self.brake else "never-brake"

    def reset(self) -> None:
        pass

    def decide(self, obs: Observation) -> bool:
        return self.brake


class Latency:
    """`policy`'s decisions applied `frames` frames late: the decision on frame i steers the
    period after frame i + frames, as a decision that takes that long to reach the brake would.

    The wrapped policy still sees every frame as it comes (its own state, e.g. the expert's
    hysteresis, follows its own decisions, not the delayed ones). For the first `frames` frames
    no decision has arrived yet and the ego drives (no brake): a late system cannot act before
    it has decided."""

    def __init__(self, policy: Policy, frames: int):
        if frames < 0:
            raise ValueError(f"latency must be at least 0 frames, got {frames}")
        self.policy, self.frames = policy, int(frames)
        self.name = f"{policy.name}+latency{self.frames}"
        self.needs_sensors = policy.needs_sensors
        self.reset()

    def reset(self) -> None:
        self.policy.reset()
        self._pending: deque[bool] = deque([False] * self.frames)

    def decide(self, obs: Observation) -> bool:
        self._pending.append(bool(self.policy.decide(obs)))
        return self._pending.popleft()


def reference_policy(name: str) -> Policy:
    """One of `REFERENCE_POLICIES`, fresh."""
    if name == "expert":
        return Expert()
    if name in ("never-brake", "always-brake"):
        return Constant(name == "always-brake")
    raise ValueError(f"unknown policy {name}; expected one of {', '.join(REFERENCE_POLICIES)}")


def recorded_action(policy: Policy, obs: Observation, brake: bool) -> Action:
    """The action a recording writes for this frame: the expert's own (the bytes `generate` has
    always written), else the action of the brake `policy` decided (`expert.driven`)."""
    if isinstance(policy, Expert) and policy.action is not None:
        return policy.action
    conflict = expert.first_conflict(obs.traffic, obs.state, expert.RELEASE_HORIZON_S)
    return expert.driven(obs.traffic, obs.state, conflict, obs.accel, obs.yaw_rate, brake)
