"""Witnesses that see and braking to learn from, measured from what the generator records.

Accident-prone trials at the generator's default camera and LiDAR (pixel and return counts
depend on both) with light background traffic; the thresholds are the visibility goals of
docs/generator.md where the small sample meets them by a margin, and a floor where it does not
(left turn: the ego also waits for the last car of the oncoming platoon, which only LiDAR sees).
"""

from __future__ import annotations

import pytest

from mmcd_data.sim.generate import GenerateConfig, trial_specs
from mmcd_data.sim.simulate import simulate
from mmcd_data.sim.visibility import TrialFrames, scenario_table

WITNESS_FLOOR = {"overtaking": 0.7, "left_turn": 0.6, "red_light": 0.8}


def _row(scenario: str, accident: bool | None, trials: int):
    cfg = GenerateConfig(
        out="unused",
        scenarios=(scenario,),
        trials=trials,
        background=6,
        accident=accident,
        progress=False,
    )
    frames = [
        TrialFrames(scenario, [f.action for f in t.frames], [f.hazard for f in t.frames])
        for t in map(simulate, trial_specs(cfg))
    ]
    (row,) = scenario_table(frames)
    return row


@pytest.mark.parametrize("scenario", sorted(WITNESS_FLOOR))
def test_a_collaborator_sees_what_the_ego_cannot(scenario):
    row = _row(scenario, accident=True, trials=2)
    assert row["accident_trials"] == 2 and row["brake_frames_judged"] >= 20
    assert row["witness"] >= WITNESS_FLOOR[scenario], row
    assert row["ego_blind"] >= 0.7, row
    # the ego stops and waits: between a quarter and four fifths of an accident-prone trial brakes,
    # so with half the trials accident-prone the set's brake share lands in 15–40 %
    assert 0.3 <= row["brake_share"] <= 0.8, row


def test_normal_overtaking_keeps_its_collaborators_in_range():
    """A normal trial's oncoming platoon starts beyond the communication range; its collaborators
    must be the cars near the ego (truck, lead, follower), or the agent count alone would tell a
    collaborative model which trials are normal (accident-prone ones always have ego + 3 or 4)."""
    cfg = GenerateConfig(
        out="unused",
        scenarios=("overtaking",),
        trials=2,
        background=6,
        accident=False,
        progress=False,
    )
    for trial in map(simulate, trial_specs(cfg)):
        counts = {len(f.agents) for f in trial.frames}
        assert min(counts) >= 4, counts
