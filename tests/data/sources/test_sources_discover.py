"""Discovery decides the format from what a path is; load reads it (our MCAP profile here)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from support.ros2_synthetic import write_carla_bag
from support.synthetic_trial import make_trial
from support.coopernaut_episode import build_episode

from mmcd_data.errors import DataError, UserError
from mmcd_data.mcap.trial_io import write_trial
from mmcd_data.sources import (
    FORMAT_COOPERNAUT,
    FORMAT_MCAP,
    FORMAT_ROSBAG2,
    SourceOptions,
    discover,
    load,
)


def test_mixed_folder_finds_each_recording_once(tmp_path):
    write_trial(make_trial(), tmp_path / "trials" / "a.mcap")
    (tmp_path / "bags").mkdir()
    write_carla_bag(tmp_path / "bags" / "drive.mcap")
    ep = build_episode(tmp_path / "coop")
    (tmp_path / "trials" / ".a.mcap.123.partial").write_bytes(b"half")
    items = discover([str(tmp_path), str(tmp_path / "trials" / "a.mcap")], SourceOptions())
    assert [(i.path, i.fmt) for i in items] == sorted(
        [
            (str(tmp_path / "bags" / "drive.mcap"), FORMAT_ROSBAG2),
            (str(ep), FORMAT_COOPERNAUT),
            (str(tmp_path / "trials" / "a.mcap"), FORMAT_MCAP),
        ]
    )
    forced = discover([str(tmp_path)], SourceOptions(fmt=FORMAT_COOPERNAUT))
    assert [i.fmt for i in forced] == [FORMAT_COOPERNAUT]


def test_our_trial_loads_through_the_interface(tmp_path):
    trial = make_trial()
    write_trial(trial, tmp_path / "a.mcap")
    (item,) = discover([str(tmp_path / "a.mcap")], SourceOptions())
    rec = load(item, SourceOptions())
    assert (
        rec.info == trial.info
        and rec.lidar["cav1"][2].value.tobytes() == trial.frames[2].agents["cav1"].lidar.tobytes()
    )
    pickle.dumps((item, SourceOptions()))  # ingest sends these to worker processes


def test_damaged_trial_is_discovered_and_refused_on_load(tmp_path):
    write_trial(make_trial(), tmp_path / "a.mcap")
    data = (tmp_path / "a.mcap").read_bytes()
    (tmp_path / "a.mcap").write_bytes(data[:100])
    (item,) = discover([str(tmp_path)], SourceOptions())
    assert item.fmt == FORMAT_MCAP
    with pytest.raises(DataError) as err:
        load(item, SourceOptions())
    assert err.value.path == str(tmp_path / "a.mcap")


def test_paths_that_are_nothing_known(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        discover([str(tmp_path / "nope")], SourceOptions())
    (tmp_path / "notes.txt").write_text("hi")
    np.save(tmp_path / "x.npy", np.zeros(3))
    with pytest.raises(DataError) as err:
        discover([str(tmp_path)], SourceOptions())
    assert "it holds: notes.txt, x.npy" in str(err.value)
    with pytest.raises(DataError, match="not a recording"):
        discover([str(tmp_path / "notes.txt")], SourceOptions())
    with pytest.raises(UserError, match="unknown source format"):
        SourceOptions(fmt="bag")


def test_episode_like_folders_are_listed_even_when_unusable(tmp_path):
    """Discovery lists what looks like a recording; loading says why it is not one."""
    ep = build_episode(tmp_path / "coop")
    for f in (ep / "measurements").iterdir():
        f.unlink()
    (tmp_path / "coop" / "lonely" / "261_LIDAR").mkdir(
        parents=True
    )  # a sensor folder, no measurements/
    items = discover([str(tmp_path)], SourceOptions())
    assert [(i.path, i.fmt) for i in items] == [
        (str(ep), FORMAT_COOPERNAUT),
        (str(tmp_path / "coop" / "lonely"), FORMAT_COOPERNAUT),
    ]
    assert all(i.root == str(tmp_path.resolve()) for i in items)
    with pytest.raises(DataError, match="empty: no <frame>.json files"):
        load(items[0], SourceOptions())
    with pytest.raises(DataError, match="no measurements/ folder"):
        load(items[1], SourceOptions())


def test_a_mcap_symlink_out_of_the_root_is_listed_without_being_opened(tmp_path, monkeypatch):
    import sys

    disc = sys.modules["mmcd_data.sources.discover"]  # the package's `discover` names the function
    write_trial(make_trial(), tmp_path / "outside.mcap")
    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "x.mcap").symlink_to(tmp_path / "outside.mcap")
    monkeypatch.setattr(disc, "read_header_profile", lambda p: pytest.fail(f"{p} was opened"))
    (item,) = discover([str(tmp_path / "src")], SourceOptions())
    assert item.fmt == FORMAT_MCAP
    with pytest.raises(DataError, match="outside the source"):
        load(item, SourceOptions())
