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

Several policies of one trial run in lockstep (`run_episodes`, `record_episodes`): while they
decide alike they share one drive, so a frame's traffic step and rendering are made once for all
of them; at their first different decision they part, each part with its own copy of the state
and of the noise generator. Each policy's `Episode` (and recording) is the one it gets alone
(tests/data/sim/test_episode.py), at the cost of the renderings its decisions make different.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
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
    SensingRig,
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
    return run_episodes(spec, [policy], options, scene)[0]


def run_episodes(
    spec: TrialSpec,
    policies: Sequence[Policy],
    options: EpisodeOptions | None = None,
    scene: Scene | None = None,
) -> list[Episode]:
    """`run_episode` of every policy (distinct objects), in their order: each episode the one
    its policy drives alone, run in lockstep (`_together`) so that policies which decide alike
    share the frames' traffic steps and renderings until their first different decision."""
    options = EpisodeOptions() if options is None else options
    limit = _limit(spec, options, scene)
    return [e for e, _ in _together(spec, policies, limit, options.clear_margin_m, scene)[0]]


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
    return record_episodes(spec, [policy], options, scene)[0]


def record_episodes(
    spec: TrialSpec,
    policies: Sequence[Policy],
    options: EpisodeOptions | None = None,
    scene: Scene | None = None,
) -> list[tuple[Episode, Trial]]:
    """`record_episode` of every policy, in lockstep as `run_episodes`."""
    options = EpisodeOptions() if options is None else options
    limit = _limit(spec, options, scene)
    ran, rig = _together(spec, policies, limit, options.clear_margin_m, scene, record=True)
    return [
        (episode, trial_of(rig, frames, f"{SOURCE} {mmcd_data.__version__} episode of {p.name}"))
        for p, (episode, frames) in zip(policies, ran, strict=True)
    ]


def expert_time_limit(
    spec: TrialSpec, options: EpisodeOptions | None = None, scene: Scene | None = None
) -> float:
    """The default time limit: LIMIT_FACTOR × the expert's time to clear `spec`'s trial."""
    options = EpisodeOptions() if options is None else options
    ref = run_episodes(spec, [Expert()], replace(options, time_limit_s=options.expert_cap_s), scene)
    return time_limit_after(ref[0], options)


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


@dataclass
class _Branch:
    """The policies (by index) that have decided alike on every frame so far, and the drive they
    share: its state, the rendering's noise generator, the watching expert and the trace are the
    same for each of them as for that policy driving alone."""

    drive: Drive
    rig: SensingRig | None
    members: list[int]
    beside: Expert | None  # with a recording: the expert that watches and never steers
    t_s: list[float] = field(default_factory=list)
    speed: list[float] = field(default_factory=list)
    brake: list[bool] = field(default_factory=list)
    gaps: list[float] = field(default_factory=list)
    ttcs: list[float | None] = field(default_factory=list)
    frames: dict[int, list[Frame]] = field(default_factory=dict)  # per member, with a recording

    def part(self, members: list[int]) -> _Branch:
        """The branch of `members`, which decide otherwise than the rest from here on: a copy of
        everything that changes (the traffic's state, the noise generator's state, the watching
        expert's hysteresis, the trace); the scene, its traffic and its geometry are shared."""
        rig = self.rig
        if rig is not None:
            rig = replace(rig, rng=copy.deepcopy(rig.rng))
        return _Branch(
            self.drive.fork(),
            rig,
            members,
            copy.deepcopy(self.beside),
            list(self.t_s),
            list(self.speed),
            list(self.brake),
            list(self.gaps),
            list(self.ttcs),
            {m: list(self.frames[m]) for m in members if m in self.frames},
        )


def _together(
    spec: TrialSpec,
    policies: Sequence[Policy],
    limit_s: float,
    margin_m: float,
    scene: Scene | None,
    record: bool = False,
) -> tuple[list[tuple[Episode, list[Frame]]], SensingRig | None]:
    """Every policy's episode (and with `record` its recorded frames), and the sensing rig.

    Lockstep: all policies start in one branch. Each frame a branch is observed once and, if any
    of its policies reads the sensors (or the episode is recorded), rendered once; each of its
    policies then decides on that same observation, and the branch moves by the shared decision.
    Where its policies decide differently, those that brake and those that do not go on as two
    branches (`_Branch.part`). A policy's episode is therefore the one it drives alone, frame for
    frame and draw for draw: its state depends only on the frames it has seen, and a branch's
    state only on the decisions its policies have all made."""
    if len({id(p) for p in policies}) != len(policies):
        raise ValueError("each policy of a lockstep run must be its own object")
    if scene is None:
        scene, noise_rng = trial_scene(spec)
    else:
        noise_rng = trial_rng(spec.seed, spec.scenario, spec.index).spawn(2)[1]
    rig = None
    if record or any(p.needs_sensors for p in policies):
        memory.keep_freed_memory()  # as in `simulate`: each frame reallocates the same arrays
        rig = sensing_rig(spec, scene, noise_rng)
    members = list(range(len(policies)))
    root = _Branch(
        Drive(scene, spec.rate_hz),
        rig,
        members,
        Expert() if record else None,
        frames={m: [] for m in members} if record else {},
    )
    for p in policies:
        p.reset()
    # the first frame at or past the limit (rounded, so a limit of k periods is frame k)
    last = math.ceil(round(limit_s * spec.rate_hz, 6))
    ended: dict[int, tuple[Episode, list[Frame]]] = {}
    branches = [root]
    while branches:
        going = []
        for branch in branches:
            outcome = _outcome(branch, scene, last, margin_m)
            if outcome is None:
                going += _decide(branch, policies, record)
                continue
            episode = _episode(branch, spec, scene, outcome, limit_s)  # one per branch
            for m in branch.members:
                ended[m] = (replace(episode, policy=policies[m].name), branch.frames.get(m, []))
        branches = going
    return [ended[m] for m in members], rig


def _outcome(
    branch: _Branch, scene: Scene, last: int, margin_m: float
) -> tuple[str, int | None] | None:
    """Observe the branch's frame and add it to the trace; the outcome it ends the episode with
    (and the actor hit), or None."""
    seen = branch.drive.observe()
    traffic, hazard = branch.drive.traffic, scene.threat
    branch.t_s.append(seen.t_s)
    branch.speed.append(seen.speed)
    if hazard is not None:
        branch.gaps.append(conflict_zone.gap(traffic, seen.poses, hazard))
        branch.ttcs.append(conflict_zone.ttc(traffic, seen.state, seen.poses, hazard))
    hit = conflict_zone.collided(traffic, seen.poses)
    if hit is not None:
        return COLLISION, hit
    if conflict_zone.cleared(scene, traffic, seen.state, seen.poses, margin_m):
        return SUCCESS, None
    if seen.frame >= last:
        return TIMEOUT, None
    return None


def _decide(branch: _Branch, policies: Sequence[Policy], record: bool) -> list[_Branch]:
    """Every member's decision on the branch's frame (rendered once, if any member reads the
    sensors or the episode is recorded); the branch moved by it, or parted where they differ."""
    seen = branch.drive.observe()
    rig, obs = branch.rig, seen
    members = [policies[m] for m in branch.members]
    reads = any(p.needs_sensors for p in members)
    if rig is not None and (record or reads):
        sight, extra = sense_frame(rig, seen)
        if reads:  # a recording alone needs the views, not a policy's observation of them
            obs = sensed(rig, seen, sight, extra)
    decided = {
        m: bool(policies[m].decide(obs if policies[m].needs_sensors else seen))
        for m in branch.members
    }
    if record:
        watched = int(branch.beside.decide(seen))
        for m, brake in decided.items():
            frame = recorded_frame(
                rig, seen, sight, extra, recorded_action(policies[m], seen, brake)
            )
            frame.action[EXPERT_BRAKE] = watched
            branch.frames[m].append(frame)
    braking = [m for m in branch.members if decided[m]]
    driving = [m for m in branch.members if not decided[m]]
    out = [branch]
    if braking and driving:  # the drivers part; the brakers keep the branch
        out = [branch.part(driving), branch]
        branch.members = braking
        branch.frames = {m: branch.frames[m] for m in braking if m in branch.frames}
    for b in out:
        b.brake.append(decided[b.members[0]])
        b.drive.move(b.brake[-1])
    return out


def _episode(
    branch: _Branch,
    spec: TrialSpec,
    scene: Scene,
    ended: tuple[str, int | None],
    limit_s: float,
) -> Episode:
    """The branch's episode, ended at its current frame (its `policy` left empty: each member's
    is the same but for its name)."""
    seen = branch.drive.observe()
    outcome, hit = ended
    hazard = scene.threat
    ttcs = [t for t in branch.ttcs if t is not None]
    brake = branch.brake
    return Episode(
        scene.scenario,
        spec.index,
        spec.seed,
        scene.accident,
        "",
        outcome,
        seen.frame,
        seen.t_s,
        hit,
        seen.t_s if outcome == SUCCESS else None,
        float(limit_s),
        hazard,
        min(branch.gaps) if branch.gaps else None,
        min(ttcs) if ttcs else None,
        sum(brake) / len(brake) if brake else 0.0,
        Trace(
            tuple(branch.t_s),
            tuple(branch.speed),
            tuple(brake),
            tuple(branch.gaps) if hazard is not None else None,
        ),
    )
