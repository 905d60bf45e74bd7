"""The one member-name parser of the data contract (docs/data-contract.md §3.2)."""

import pytest

from mmcd_data import schema


@pytest.mark.parametrize(
    "name, expected",
    [
        ("ego.rgb.jpg", ("ego", "rgb")),
        ("cav3.lidar.npy", ("cav3", "lidar")),
        ("uav1.rgb.jpg", ("uav1", "rgb")),
        ("meta.json", (None, None)),
        ("brake.cls", (None, None)),
    ],
)
def test_member_modality_of_contract_members(name, expected):
    assert schema.member_modality(name) == expected
    assert schema.member_modality_problem(name) == (*expected, None)


@pytest.mark.parametrize(
    "name", ["ego.depth.png", "cav1.rgb.png", "notes.txt", "cav0.rgb.jpg", "ego", "ego.lidar.npy.x"]
)
def test_member_modality_names_what_is_wrong(name):
    agent, modality, problem = schema.member_modality_problem(name)
    assert (agent, modality) == (None, None) and name in problem
    with pytest.raises(ValueError, match="unexpected sample member"):
        schema.member_modality(name)


@pytest.mark.parametrize(
    "trial, frame", [("overtaking-0003", 12), ("my_source_run_7", 0), ("t", 999_999)]
)
def test_parse_sample_key_inverts_sample_key(trial, frame):
    assert schema.parse_sample_key(schema.sample_key(trial, frame)) == (trial, frame)


@pytest.mark.parametrize(
    "key",
    ["overtaking-0003", "overtaking-0003_12", "overtaking-0003_00001x", "a.b_000001", "_000001"],
)
def test_parse_sample_key_refuses_what_sample_key_never_writes(key):
    with pytest.raises(ValueError, match="is not '{trial_id}_{frame:06d}'"):
        schema.parse_sample_key(key)
