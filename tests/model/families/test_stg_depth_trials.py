"""STG (mmcd_model/families/stg.py) on a set where only some trials have depth (a depth camera left
out at ingest, or never recorded: docs/data-contract.md §3.6): it uses the trials with the ego's
depth, says which in one line (and in metrics.json), and refuses a split with none, naming what is
missing."""

from __future__ import annotations

import pytest

from mmcd_data.errors import UserError
from mmcd_data.ingest.dataset import IngestConfig
from mmcd_data.ingest.dataset import run as ingest
from mmcd_data.sim.generate import GenerateConfig
from mmcd_data.sim.generate import run as generate
from mmcd_data.sim.sensors import CameraSpec, LidarSpec
from mmcd_data.split.trials import SplitConfig
from mmcd_data.split.trials import run as split
from mmcd_model.families import stg, stg_run


def _generate(out, scenario, depth):
    generate(
        GenerateConfig(
            out=out,
            scenarios=(scenario,),
            trials=2,
            frames=5,
            background=1,
            workers=1,
            lidar=LidarSpec(channels=4, azimuths=16),
            camera=CameraSpec(width=64, height=48),
            progress=False,
            depth=depth,
        )
    )


@pytest.fixture(scope="module")
def mixed(module_tmp_path):
    """red_light with depth, overtaking without; one train and one test trial of each."""
    _generate(module_tmp_path / "src" / "rgbd", "red_light", True)
    _generate(module_tmp_path / "src" / "rgb", "overtaking", False)
    ds = module_tmp_path / "ds"
    ingest(IngestConfig(sources=(str(module_tmp_path / "src"),), out=str(ds), progress=False))
    split(SplitConfig(ds, cases=("A",), train=1, test=1, min_shards=1, probe=False))
    return ds


def test_only_the_trials_with_depth_are_used_and_the_line_says_which(mixed):
    folder = mixed / "cases" / "A" / "train"
    data = stg.load_graph_set(folder, stg.STGConfig())
    assert len(data.used_trials) == 1 and data.used_trials[0].startswith("red_light-")
    assert len(data.skipped_trials) == 1 and data.skipped_trials[0].startswith("overtaking-")
    assert len(data.items) == 5 and set(data.scenarios) == {"red_light"}
    assert all(k.startswith(data.used_trials[0]) for k in data.keys)
    assert data.usage(folder) == (
        f"STG: {folder}: 1 of 2 trial(s) have depth and are used; without depth, not used: "
        f"{data.skipped_trials[0]}"
    )
    assert stg_run.missing_depth(mixed / "cases" / "A") is None  # not only the first shard


def test_a_split_whose_trials_have_no_depth_is_refused_naming_what_is_missing(
    mixed, module_tmp_path
):
    rgb_only = module_tmp_path / "rgb_only"
    ingest(
        IngestConfig(
            sources=(str(module_tmp_path / "src" / "rgb"),), out=str(rgb_only), progress=False
        )
    )
    split(SplitConfig(rgb_only, cases=("A",), train=1, test=1, min_shards=1, probe=False))
    with pytest.raises(UserError) as err:
        stg.load_graph_set(rgb_only / "cases" / "A" / "train", stg.STGConfig())
    assert str(err.value).startswith(f"{rgb_only.resolve()}: no depth images (ego.depth.npy) in ")
    assert "of the 1 trial(s) of " in str(err.value) and "--depth" in str(err.value)
    assert "\n" not in str(err.value)
    assert "holds no depth images" in stg_run.missing_depth(rgb_only / "cases" / "A")
