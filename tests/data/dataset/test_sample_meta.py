"""meta.json: its keys declared once in schema, and the one reader
(mmcd_data.dataset.sample_meta)."""

import numpy as np
import pytest
from support.synthetic_trial import make_trial

from mmcd_data import schema
from mmcd_data.dataset import sample_meta
from mmcd_data.dataset.samples import trial_samples
from mmcd_data.errors import DataError

META_KEYS = {v for k, v in vars(schema).items() if k.startswith("META_")}


def test_every_key_the_writer_uses_is_declared_in_schema():
    sample = next(trial_samples(make_trial(n_frames=2, agents=("ego", "cav1"), hazard=True)))
    meta = sample_meta.decode(sample[schema.MEMBER_META], "s")
    assert set(meta) <= META_KEYS
    for entry in sample_meta.agents(meta).values():
        assert set(entry) <= META_KEYS


def test_the_reader_gives_the_poses_as_written():
    trial = make_trial(n_frames=1, agents=("ego", "cav1"))
    meta = sample_meta.decode(next(trial_samples(trial))[schema.MEMBER_META], "s")
    pose = sample_meta.agent_matrix(meta, "cav1", schema.META_POSE, "s")
    assert pose.dtype == np.float64 and np.array_equal(pose, trial.frames[0].agents["cav1"].pose)
    assert (
        sample_meta.agent_matrix(meta, "cav2", schema.META_LIDAR_MOUNT, "s", required=False) is None
    )


@pytest.mark.parametrize(
    "data, problem",
    [
        (None, "sample lacks meta.json"),
        (b"{not json", "meta.json is not JSON"),
        (b"[1, 2]", "meta.json is not a JSON object"),
    ],
)
def test_a_missing_or_malformed_meta_json_names_the_sample(data, problem):
    with pytest.raises(DataError, match=f"^shard.tar:t_000001: {problem}"):
        sample_meta.decode(data, "shard.tar:t_000001")


def test_a_missing_or_malformed_matrix_names_the_agent_and_key():
    meta = {schema.META_AGENTS: {"ego": {schema.META_POSE: [[1, 0], [0, 1]]}, "cav1": {}}}
    with pytest.raises(
        DataError, match=r"s: meta.json: 'pose' of agent 'ego' is not a finite 4×4 matrix"
    ):
        sample_meta.agent_matrix(meta, "ego", schema.META_POSE, "s")
    with pytest.raises(DataError, match=r"s: meta.json has no 'pose' for agent 'cav1'"):
        sample_meta.agent_matrix(meta, "cav1", schema.META_POSE, "s")
    ragged = {schema.META_AGENTS: {"ego": {schema.META_POSE: [[1, 0], [0]]}}}
    with pytest.raises(DataError, match="not a finite 4×4 matrix"):
        sample_meta.agent_matrix(ragged, "ego", schema.META_POSE, "s")
    nan = {schema.META_AGENTS: {"ego": {schema.META_POSE: np.full((4, 4), np.nan).tolist()}}}
    with pytest.raises(DataError, match="not a finite 4×4 matrix"):
        sample_meta.agent_matrix(nan, "ego", schema.META_POSE, "s", required=False)
