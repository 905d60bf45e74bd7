"""Closed-loop episodes: one trial's scene driven by a policy until an outcome (docs/generator.md
§11).

An episode is the frame loop of a recording (`drive.py`: sense, decide, move) without the
recording, run for as long as it takes. At every frame, before the policy decides, the first
that holds ends it:

1. collision: the ego's footprint overlaps another actor's (`conflict_zone.collided`: the
   traffic's separating-axis test with no safety margin); the nearest such actor is recorded;
2. success: the ego has cleared its scenario's conflict zone by the margin
   (`conflict_zone.cleared`);
3. timeout: the frame's time has reached the time limit: the caller's, or by default twice the
   time the expert takes to clear the same trial (found by running the expert's episode, itself
   capped at `EpisodeOptions.expert_cap_s`; an expert that does not clear within it leaves the
   cap as the limit).

The scene is the trial's (`simulate.trial_scene`: the same draws as `mmcd-data generate`), so
for a policy that decides like the expert the first frames are the recorded ones. Sensors are
rendered only for a policy that declares `needs_sensors`, or for a recorded episode
(`record_episode`, a `Trial` of every decided frame as `simulate` records one), with the trial's
own noise generator; rendering draws nothing the decisions depend on, so a recorded episode is
the same `Episode`. Nothing reads a clock or a global random generator: the same trial and policy
give the same `Episode`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import mmcd_data
from mmcd_data.errors import UserError
from mmcd_data.sim import conflict_zone, memory
from mmcd_data.sim.drive import Drive
from mmcd_data.sim.generate import GenerateConfig, trial_specs
from mmcd_data.sim.policies import Expert, Policy, recorded_action
from mmcd_data.sim.scenarios import Scene
from mmcd_data.sim.simulate import (
    SOURCE,
    TrialSpec,
    recorded_frame,
    sense_frame,
    sensed,
    sensing_rig,
    trial_of,
    trial_rng,
    trial_scene,
)
from mmcd_data.trial import Frame, Trial

SUCCESS, COLLISION, TIMEOUT = "success", "collision", "timeout"
CLEAR_MARGIN_M = 2.0  # beyond the conflict zone's far edge: about half a car length
LIMIT_FACTOR = 2.0  # the default time limit, in multiples of the expert's time to clear
EXPERT_CAP_S = 60.0  # ten times the recorded 6 s: the expert clears every trial well within it
# The key a recorded episode adds to each frame's action: the expert's own brake (0/1) on that
# frame, beside the policy's, so a recording of any policy still carries the label.
EXPERT_BRAKE = "expert_brake"


@dataclass(frozen=True)
class EpisodeOptions:
    time_limit_s: float | None = None  # None: LIMIT_FACTOR × the expert's time to clear
    clear_margin_m: float = CLEAR_MARGIN_M
    expert_cap_s: float = EXPERT_CAP_S  # how long the expert's own episode may run

    def __post_init__(self) -> None:
        if self.time_limit_s is not None and not self.time_limit_s > 0:
            raise UserError(f"time limit must be positive, got {self.time_limit_s}")
        if not self.expert_cap_s > 0:
            raise UserError(f"the expert's cap must be positive, got {self.expert_cap_s}")
        if not self.clear_margin_m >= 0:
            raise UserError(f"clearing margin must be at least 0, got {self.clear_margin_m}")


@dataclass(frozen=True)
class Trace:
    """Per frame, for figures. `t_s`, `speed` and `hazard_gap_m` cover frames 0 to the outcome
    frame; `brake[k]` is the decision on frame k (for the period after it), so it is one
    shorter: at the outcome frame nothing is decided."""

    t_s: tuple[float, ...]
    speed: tuple[float, ...]  # the ego's, m/s
    brake: tuple[bool, ...]
    hazard_gap_m: tuple[float, ...] | None  # footprint to footprint; None without a hazard


@dataclass(frozen=True)
class Episode:
    scenario: str
    index: int
    seed: int
    accident: bool  # whether the trial is accident-prone (it has a threat)
    policy: str
    outcome: str  # SUCCESS, COLLISION or TIMEOUT
    frame: int  # the frame the outcome was reached at
    time_s: float  # its time, frame / rate
    collided_actor: int | None  # the actor hit, on a collision
    time_to_clear_s: float | None  # time_s on a success
    time_limit_s: float
    hazard: int | None  # the scenario's threat (None in a normal trial)
    min_gap_m: float | None  # least footprint distance to the hazard over the episode
    min_ttc_s: float | None  # least constant-velocity TTC to it; None if never on a course to meet
    brake_share: float  # share of the decisions that braked
    trace: Trace

    def summary(self) -> dict:
        """Everything but the traces, as plain values."""
        return {k: v for k, v in self.__dict__.items() if k != "trace"}


def episode_spec(
    scenario: str, index: int, seed: int = 0, accident: bool | None = None, **options
) -> TrialSpec:
    """The spec of trial `index` of `mmcd-data generate --seed seed` (its defaults, or the
    `GenerateConfig` fields given in `options`): accident-prone as `generate` makes it (at the
    default share of one half, the odd indices), unless `accident` says otherwise."""
    cfg = GenerateConfig(
        Path("."),
        scenarios=(scenario,),
        trials=index + 1,
        seed=seed,
        accident=accident,
        progress=False,
        **options,
    )
    return trial_specs(cfg)[index]


def run_episode(
    spec: TrialSpec,
    policy: Policy,
    options: EpisodeOptions | None = None,
    scene: Scene | None = None,
) -> Episode:
    """One episode of `spec`'s trial driven by `policy` (`spec.frames`, the recording's length,
    does not bound it: the outcome does). `scene` replaces the trial's scene with one built
    elsewhere (a test's); `spec` then gives only the rate, the sensors and their noise."""
    options = EpisodeOptions() if options is None else options
    return _run(spec, policy, _limit(spec, options, scene), options.clear_margin_m, scene)[0]


def record_episode(
    spec: TrialSpec,
    policy: Policy,
    options: EpisodeOptions | None = None,
    scene: Scene | None = None,
) -> tuple[Episode, Trial]:
    """`run_episode`, and the episode as a recording: every decided frame (not the outcome frame,
    where nothing is decided) rendered through every agent's sensors whether the policy reads them
    or not, and recorded as `simulate` records a frame, the action being the policy's
    (`policies.recorded_action`) with `EXPERT_BRAKE` beside it: the decision of an expert that
    watches the same drive (its hysteresis following its own decisions) and never steers."""
    options = EpisodeOptions() if options is None else options
    limit = _limit(spec, options, scene)
    episode, frames, rig = _run(spec, policy, limit, options.clear_margin_m, scene, record=True)
    origin = f"{SOURCE} {mmcd_data.__version__} episode of {policy.name}"
    return episode, trial_of(rig, frames, origin)


def expert_time_limit(
    spec: TrialSpec, options: EpisodeOptions | None = None, scene: Scene | None = None
) -> float:
    """The default time limit: LIMIT_FACTOR × the expert's time to clear `spec`'s trial."""
    options = EpisodeOptions() if options is None else options
    ref = _run(spec, Expert(), options.expert_cap_s, options.clear_margin_m, scene)[0]
    return time_limit_after(ref, options)


def time_limit_after(expert: Episode, options: EpisodeOptions | None = None) -> float:
    """The default time limit given the expert's own episode of the trial, run to
    `options.expert_cap_s` (a caller that needs that episode anyway, to compare against, then
    runs it once)."""
    options = EpisodeOptions() if options is None else options
    return LIMIT_FACTOR * expert.time_s if expert.outcome == SUCCESS else options.expert_cap_s


def _limit(spec: TrialSpec, options: EpisodeOptions, scene: Scene | None) -> float:
    if options.time_limit_s is not None:
        return options.time_limit_s
    return expert_time_limit(spec, options, scene)


def _run(
    spec: TrialSpec,
    policy: Policy,
    limit_s: float,
    margin_m: float,
    scene: Scene | None,
    record: bool = False,
):
    """The episode, and with `record` its recorded frames and the sensing rig that made them."""
    if scene is None:
        scene, noise_rng = trial_scene(spec)
    else:
        noise_rng = trial_rng(spec.seed, spec.scenario, spec.index).spawn(2)[1]
    drive = Drive(scene, spec.rate_hz)
    rig = None
    if policy.needs_sensors or record:
        memory.keep_freed_memory()  # as in `simulate`: each frame reallocates the same arrays
        rig = sensing_rig(spec, scene, noise_rng)
    beside = Expert() if record else None  # watches, never steers: the recording's label
    frames: list[Frame] = []
    # the first frame at or past the limit (rounded, so a limit of k periods is frame k)
    last = math.ceil(round(limit_s * spec.rate_hz, 6))
    hazard, traffic = scene.threat, drive.traffic
    policy.reset()
    t_s, speed, brake, gaps, ttcs = [], [], [], [], []
    while True:
        seen = drive.observe()
        t_s.append(seen.t_s)
        speed.append(seen.speed)
        if hazard is not None:
            gaps.append(conflict_zone.gap(traffic, seen.poses, hazard))
            ttcs.append(conflict_zone.ttc(traffic, seen.state, seen.poses, hazard))
        hit = conflict_zone.collided(traffic, seen.poses)
        if hit is not None:
            outcome = COLLISION
        elif conflict_zone.cleared(scene, traffic, seen.state, seen.poses, margin_m):
            outcome = SUCCESS
        elif seen.frame >= last:
            outcome = TIMEOUT
        else:
            outcome = None
        if outcome is not None:
            break
        obs = seen
        if rig is not None:
            sight, extra = sense_frame(rig, seen)
            obs = sensed(rig, seen, sight) if policy.needs_sensors else seen
        brake.append(bool(policy.decide(obs)))
        if beside is not None:
            act = recorded_action(policy, seen, brake[-1])
            frame = recorded_frame(rig, seen, sight, extra, act)
            frame.action[EXPERT_BRAKE] = int(beside.decide(seen))
            frames.append(frame)
        drive.move(brake[-1])
    ttcs = [t for t in ttcs if t is not None]
    episode = Episode(
        scene.scenario,
        spec.index,
        spec.seed,
        scene.accident,
        policy.name,
        outcome,
        seen.frame,
        seen.t_s,
        hit,
        seen.t_s if outcome == SUCCESS else None,
        float(limit_s),
        hazard,
        min(gaps) if gaps else None,
        min(ttcs) if ttcs else None,
        sum(brake) / len(brake) if brake else 0.0,
        Trace(tuple(t_s), tuple(speed), tuple(brake), tuple(gaps) if hazard is not None else None),
    )
    return episode, frames, rig
