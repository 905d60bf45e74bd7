"""The one member-name parser of the data contract (docs/data-contract.md §3.2)."""

import pytest

from mmcd_data import schema


@pytest.mark.parametrize("name, expected", [
    ("ego.rgb.jpg", ("ego", "rgb")),
    ("cav3.lidar.npy", ("cav3", "lidar")),
    ("uav1.rgb.jpg", ("uav1", "rgb")),
    ("meta.json", (None, None)),
    ("brake.cls", (None, None)),
])
def test_member_modality_of_contract_members(name, expected):
    assert schema.member_modality(name) == expected
    assert schema.member_modality_problem(name) == (*expected, None)


@pytest.mark.parametrize("name", ["ego.depth.png", "cav1.rgb.png", "notes.txt", "cav0.rgb.jpg", "ego", "ego.lidar.npy.x"])
def test_member_modality_names_what_is_wrong(name):
    agent, modality, problem = schema.member_modality_problem(name)
    assert (agent, modality) == (None, None) and name in problem
    with pytest.raises(ValueError, match="unexpected sample member"):
        schema.member_modality(name)
