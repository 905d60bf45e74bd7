"""Closed-loop episodes and the policies that drive the frame loop (docs/generator.md §11)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_data.mcap.trial_io import read_recording
from mmcd_data.sim import conflict_zone, world
from mmcd_data.sim.drive import Observation
from mmcd_data.sim.episode import (
    COLLISION,
    SUCCESS,
    TIMEOUT,
    EpisodeOptions,
    episode_spec,
    record_episode,
    record_episodes,
    run_episode,
    run_episodes,
)
from mmcd_data.sim.generate import GenerateConfig, generate_one, trial_specs
from mmcd_data.sim.meshes import random_paint, random_shape
from mmcd_data.sim.policies import (
    REFERENCE_POLICIES,
    Constant,
    Expert,
    Latency,
    reference_policy,
)
from mmcd_data.sim.routes import RouteTable
from mmcd_data.sim.scenarios import Scene
from mmcd_data.sim.sensors import CameraSpec, LidarSpec
from mmcd_data.sim.shading import random_lighting
from mmcd_data.sim.simulate import simulate
from mmcd_data.sim.traffic import Actor

TINY = dict(background=4, lidar=LidarSpec(channels=8, azimuths=32), camera=CameraSpec(32, 24))
FRAMES = 10  # red_light-0001 (tiny) starts braking on frame 5
ACCIDENT, NORMAL = 1, 0  # trial indices: at generate's default share the odd ones brake


class Logged:
    """A policy's decisions, kept as it makes them (and, if asked, the sensor views it got)."""

    def __init__(self, policy, needs_sensors: bool | None = None):
        self.policy, self.name = policy, policy.name
        self.needs_sensors = policy.needs_sensors if needs_sensors is None else needs_sensors
        self.decisions: list[bool] = []
        self.views: list = []

    def reset(self) -> None:
        self.policy.reset()
        self.decisions, self.views = [], []

    def decide(self, obs: Observation) -> bool:
        self.views.append(obs.agents)
        self.decisions.append(bool(self.policy.decide(obs)))
        return self.decisions[-1]


class Scripted:
    """Brakes on the frames listed, drives on the others."""

    name, needs_sensors = "scripted", False

    def __init__(self, frames):
        self.frames = set(frames)

    def reset(self) -> None:
        pass

    def decide(self, obs: Observation) -> bool:
        return obs.frame in self.frames


class ByPixels:
    """Reads the sensors and brakes when a checksum of the ego's JPEG (salted) is odd: decisions
    that follow the rendered noise, so a frame rendered from a wrong noise state, or a wrong
    traffic state, would be decided otherwise."""

    needs_sensors = True

    def __init__(self, salt: int):
        self.salt, self.name = salt, f"pixels{salt}"

    def reset(self) -> None:
        pass

    def decide(self, obs: Observation) -> bool:
        digest = hashlib.blake2b(obs.agents[schema.EGO].rgb_jpeg, salt=bytes([self.salt])).digest()
        return bool(digest[0] % 2)


def _lockstep_policies():
    return [
        Expert(),
        Constant(False),
        Constant(True),
        Scripted({2, 3}),
        Latency(Expert(), 2),
        ByPixels(1),
        ByPixels(2),
        Logged(ByPixels(3)),
    ]


def test_policies_in_lockstep_drive_as_each_alone():
    """One lockstep run of policies that part at different frames (rendering or not) gives every
    policy the episode, and the very sensor views, it gets driving alone."""
    spec = episode_spec("red_light", ACCIDENT, **TINY)
    options = EpisodeOptions(time_limit_s=2.0)
    together = _lockstep_policies()
    episodes = run_episodes(spec, together, options)
    alone = _lockstep_policies()
    assert episodes == [run_episode(spec, p, options) for p in alone]
    assert together[-1].views and len(together[-1].views) == len(alone[-1].views)
    for mine, its in zip(together[-1].views, alone[-1].views, strict=True):
        assert mine[schema.EGO].rgb_jpeg == its[schema.EGO].rgb_jpeg
        np.testing.assert_array_equal(mine[schema.EGO].lidar, its[schema.EGO].lidar)
    pixels = [e.trace.brake for e in episodes[5:]]
    assert len(set(pixels)) == 3 and any(pixels[0]) and not all(pixels[0])  # they do part
    with pytest.raises(ValueError, match="its own object"):
        expert = Expert()
        run_episodes(spec, [expert, expert], options)


def test_recorded_lockstep_episodes_are_each_recorded_alone():
    spec = episode_spec("left_turn", ACCIDENT, **TINY)
    options = EpisodeOptions(time_limit_s=1.0)
    together = record_episodes(spec, [ByPixels(1), Constant(True), ByPixels(2)], options)
    for (episode, trial), policy in zip(together, [ByPixels(1), Constant(True), ByPixels(2)]):
        own, own_trial = record_episode(spec, policy, options)
        assert episode == own and trial.info == own_trial.info
        assert len(trial.frames) == len(own_trial.frames) == len(episode.trace.brake)
        for frame, theirs in zip(trial.frames, own_trial.frames, strict=True):
            assert frame.action == theirs.action and frame.hazard == theirs.hazard
            assert frame.actors == theirs.actors
            for name, view in frame.agents.items():
                assert view.rgb_jpeg == theirs.agents[name].rgb_jpeg
                np.testing.assert_array_equal(view.lidar, theirs.agents[name].lidar)
    assert together[0][0].trace.brake != together[2][0].trace.brake


def test_accident_prone_trials_are_the_odd_indices_and_bad_options_are_refused():
    assert [episode_spec("left_turn", i).accident for i in range(4)] == [False, True, False, True]
    assert [reference_policy(n).name for n in REFERENCE_POLICIES] == list(REFERENCE_POLICIES)
    with pytest.raises(ValueError, match="unknown policy"):
        reference_policy("sometimes")
    with pytest.raises(UserError, match="time limit must be positive"):
        EpisodeOptions(time_limit_s=0.0)


def test_the_expert_in_the_loop_is_the_recorded_expert(tmp_path):
    """Frame by frame, the expert's episode brakes as `generate` recorded it, at the recorded
    speed; a policy that asks for sensors sees the very views recorded."""
    cfg = GenerateConfig(tmp_path, scenarios=("red_light",), trials=2, frames=FRAMES, **TINY)
    spec = trial_specs(cfg)[ACCIDENT]
    assert spec == episode_spec("red_light", ACCIDENT, frames=FRAMES, **TINY)
    recorded = [a.value for a in read_recording(generate_one(spec, tmp_path)).actions]
    logged = Logged(Expert(), needs_sensors=True)
    ep = run_episode(spec, logged, EpisodeOptions(time_limit_s=FRAMES / spec.rate_hz))
    assert ep.outcome == TIMEOUT and ep.frame == FRAMES and len(ep.trace.brake) == FRAMES
    assert list(ep.trace.brake) == [bool(a["brake"]) for a in recorded]
    assert 0 < sum(ep.trace.brake) < FRAMES  # both decisions are compared
    assert [round(v, 6) for v in ep.trace.speed[:FRAMES]] == [a["speed"] for a in recorded]
    trial = simulate(spec)
    for views, frame in zip(logged.views, trial.frames, strict=True):
        assert list(views) == list(frame.agents)
        for name, view in views.items():
            assert view.rgb_jpeg == frame.agents[name].rgb_jpeg
            np.testing.assert_array_equal(view.lidar, frame.agents[name].lidar)
            np.testing.assert_array_equal(view.pose, frame.agents[name].pose)
    # without sensors the decisions are the same, and no view is rendered
    blind = Logged(Expert())
    run_episode(spec, blind, EpisodeOptions(time_limit_s=FRAMES / spec.rate_hz))
    assert blind.decisions == logged.decisions and set(map(type, blind.views)) == {type(None)}


def test_simulate_records_another_policy_as_it_drove():
    spec = episode_spec("overtaking", ACCIDENT, frames=3, **TINY)
    trial = simulate(spec, policy=Constant(True))
    assert len(trial.frames) == 3
    assert [f.action["brake"] for f in trial.frames] == [1, 1, 1]
    assert all(f.action["brake_raw"] == 1.0 for f in trial.frames)


@pytest.mark.parametrize("scenario", schema.GROUND_SCENARIOS)
def test_reference_policies_in_every_ground_scenario(scenario):
    """The expert clears accident-prone and normal trials without a collision; never braking
    runs into the hazard of an accident-prone one; always braking never clears."""
    for index in (ACCIDENT, NORMAL):
        spec = episode_spec(scenario, index)
        ep = run_episode(spec, Expert())
        assert ep.outcome == SUCCESS and ep.collided_actor is None, ep.summary()
        assert ep.time_to_clear_s == ep.time_s and ep.time_limit_s == 2 * ep.time_s
        assert ep.accident == (index == ACCIDENT)
        if index == ACCIDENT:
            assert ep.brake_share > 0 and ep.min_gap_m > 0 and ep.hazard is not None
        else:
            assert ep.hazard is None and ep.min_gap_m is None and ep.trace.hazard_gap_m is None
    reckless = run_episode(episode_spec(scenario, ACCIDENT), reference_policy("never-brake"))
    assert reckless.outcome == COLLISION and reckless.collided_actor is not None
    assert reckless.brake_share == 0.0 and reckless.min_gap_m == 0.0 and reckless.min_ttc_s == 0.0
    stuck = run_episode(episode_spec(scenario, NORMAL), reference_policy("always-brake"))
    assert stuck.outcome == TIMEOUT and stuck.brake_share == 1.0
    assert stuck.frame == round(stuck.time_limit_s * 10) and stuck.trace.speed[-1] == 0.0


def _crossroads(*others: tuple[str, str, float, float]) -> Scene:
    """A red-light junction with only the ego (eastbound, 8 m/s, 30 m before the cross street)
    and `others` (role, lane, position along the lane's axis, kind): each one parked there."""
    rng = np.random.default_rng(0)
    layout = world.crossroads(rng)
    lanes = list(layout.lanes)
    e = world.EXTENT

    def actor(role, kind, lane, s, v):
        return Actor(role, random_shape(kind, rng), random_paint(rng), lanes.index(lane), s, v, v)

    actors = [actor("ego", "car", "east_through", e - 30.0, 8.0)]
    for role, lane, s, kind in others:
        actors.append(actor(role, kind, lane, s, 0.0))
    threat = 1 if others else None
    routes = RouteTable(list(layout.lanes.values()))
    return Scene(
        "red_light", True, layout, routes, actors, 0, threat, {}, None, None, random_lighting(rng)
    )


def test_collision_is_detected_on_a_constructed_scene():
    """A car parked across the ego's lane (IDM does not follow a crossing car): the ego drives
    into it at constant speed, and the collision is the first frame their footprints touch."""
    scene = _crossroads(("threat", "south", world.EXTENT + 5.25, "car"))  # at y = −5.25
    traffic = scene.traffic()
    poses = traffic.poses(traffic.initial_state())
    ego, car = scene.actors
    reach = poses[0][1] - car.shape.width / 2 - (poses[0][0] + ego.shape.length / 2)
    t_meet = reach / 8.0
    ttc = conflict_zone.ttc(traffic, traffic.initial_state(), poses, 1)
    assert ttc == pytest.approx(t_meet)
    ep = run_episode(episode_spec("red_light", 0), Constant(False), scene=scene)
    assert ep.outcome == COLLISION and ep.collided_actor == 1
    assert t_meet <= ep.time_s < t_meet + 0.1 and ep.frame == round(ep.time_s * 10)
    assert ep.trace.hazard_gap_m[-1] == 0.0 and ep.trace.hazard_gap_m[-2] > 0.0
    assert ep.time_to_clear_s is None and ep.min_ttc_s == 0.0


def test_timeout_and_success_on_constructed_scenes():
    """A truck parked in the ego's lane before the junction: it stops behind it until the limit.
    Alone, the ego clears the cross street once its rear is 2 m past it."""
    blocked = _crossroads(("truck", "east_through", world.EXTENT - 12.0, "truck"))
    options = EpisodeOptions(time_limit_s=3.0)
    ep = run_episode(episode_spec("red_light", 0), Constant(False), options, scene=blocked)
    assert ep.outcome == TIMEOUT and ep.frame == 30 and ep.time_s == 3.0
    assert ep.collided_actor is None and ep.min_gap_m > 0
    alone = _crossroads()
    free = run_episode(episode_spec("red_light", 0), Constant(False), scene=alone)
    length = alone.actors[0].shape.length
    t_clear = (world.CROSS_HALF + 2.0 + length / 2 - (-30.0)) / 8.0  # rear 2 m past x = 3.5
    assert free.outcome == SUCCESS and t_clear <= free.time_s < t_clear + 0.1
    assert free.time_to_clear_s == free.time_s
    # the default limit: twice the expert's time to clear, which on an empty road is the same
    assert free.time_limit_s == 2 * free.time_s
    ep = run_episode(episode_spec("red_light", 0), Constant(True), scene=alone)
    assert ep.outcome == TIMEOUT and ep.time_limit_s == 2 * free.time_s


def test_latency_delays_each_decision_by_exactly_k_frames():
    spec = episode_spec("left_turn", ACCIDENT)
    options = EpisodeOptions(time_limit_s=2.0)
    for k in (0, 1, 3):
        ep = run_episode(spec, Latency(Scripted({2, 3, 9}), k), options)
        assert [i for i, b in enumerate(ep.trace.brake) if b] == [2 + k, 3 + k, 9 + k]
    # the expert behind a latency: what it decided on frame i is applied on frame i + k
    k = 4
    inner = Logged(Expert())
    ep = run_episode(spec, Latency(inner, k), EpisodeOptions(time_limit_s=60.0))
    assert len(inner.decisions) == len(ep.trace.brake) and any(inner.decisions)
    assert list(ep.trace.brake) == [False] * k + inner.decisions[:-k]
    assert ep.policy == "expert+latency4"
    prompt = run_episode(spec, Latency(Expert(), 0), EpisodeOptions(time_limit_s=60.0))
    assert prompt.trace == run_episode(spec, Expert(), EpisodeOptions(time_limit_s=60.0)).trace
    with pytest.raises(ValueError, match="at least 0"):
        Latency(Expert(), -1)


def test_same_trial_and_policy_same_episode():
    spec = episode_spec("overtaking", ACCIDENT)
    policy = Latency(Expert(), 2)
    first, again = run_episode(spec, policy), run_episode(spec, policy)
    assert first == again
    assert run_episode(spec, Constant(False)) == run_episode(spec, Constant(False))
