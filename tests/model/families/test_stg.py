"""The STG baseline (mmcd_model/families/stg.py) on a tiny generated RGB-D set: graphs come from the
case folder's depth members, the connected variant reads the collaborators' messages (PS = their
bytes), a few training steps lower the loss, and a set without depth is refused naming the
dataset."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mmcd_data.errors import UserError
from mmcd_data.ingest.dataset import IngestConfig
from mmcd_data.ingest.dataset import run as ingest
from mmcd_data.sim.generate import GenerateConfig
from mmcd_data.sim.generate import run as generate
from mmcd_data.sim.sensors import CameraSpec, LidarSpec
from mmcd_data.split.trials import SplitConfig
from mmcd_data.split.trials import run as split
from mmcd_model.families import stg


def tiny_dataset(root, depth):
    generate(
        GenerateConfig(
            out=root / "src",
            scenarios=("red_light",),
            trials=2,
            frames=6,
            background=2,
            workers=1,
            lidar=LidarSpec(channels=4, azimuths=16),
            camera=CameraSpec(width=96, height=72),
            progress=False,
            depth=depth,
        )
    )
    ingest(
        IngestConfig(
            sources=(str(root / "src"),), out=str(root / "ds"), progress=False, min_shards=1
        )
    )
    split(SplitConfig(root / "ds", cases=("A", "A-solo"), train=1, test=1, min_shards=1))
    return root / "ds"


@pytest.fixture(scope="module")
def rgbd(module_tmp_path):
    return tiny_dataset(module_tmp_path, depth=True)


def test_connected_graphs_read_the_collaborators_messages(rgbd):
    cfg = stg.STGConfig(collaborative=True)
    data = stg.load_graph_set(rgbd / "cases" / "A" / "train", cfg)
    assert len(data.items) == 6 and set(data.brake) <= {0.0, 1.0}
    assert any(
        it.collaborator.any() for it in data.items
    )  # nodes that only a collaborator's bytes gave
    sizes = [s for it in data.items for s in it.message_bytes]
    assert sizes and stg.ps_bytes(data) == pytest.approx(np.mean(sizes))
    solo = stg.load_graph_set(
        rgbd / "cases" / "A-solo" / "train", stg.STGConfig(collaborative=False)
    )
    assert not any(it.collaborator.any() for it in solo.items) and stg.ps_bytes(solo) == 0.0
    with pytest.raises(UserError, match="solo"):
        stg.load_graph_set(rgbd / "cases" / "A-solo" / "train", cfg)


def test_a_few_steps_lower_the_loss(rgbd):
    cfg = stg.STGConfig(collaborative=True, epochs=25, batch_size=6, hidden=32)
    data = stg.load_graph_set(rgbd / "cases" / "A" / "train", cfg)
    data.brake[:] = np.arange(len(data.brake)) % 2  # a label to fit whatever the tiny trial holds
    model, history = stg.fit_stg(data, cfg)
    assert history[-1] < 0.7 * history[0]
    p = stg.predict_stg(model, data)
    assert p.shape == (len(data.items),) and np.all((p >= 0) & (p <= 1))


def test_network_is_heterogeneous_and_handles_empty_graphs():
    net = stg.build_stg(stg.STGConfig(hidden=8, rounds=1))
    x = torch.randn(3, stg.NODE_FEATURES)
    item = stg.GraphItem(
        x,
        torch.tensor([False, True, True]),
        torch.tensor([[0, 1], [1, 2]]),
        torch.tensor([0, 1]),
        (),
    )
    empty = stg.GraphItem(
        torch.zeros(0, stg.NODE_FEATURES),
        torch.zeros(0, dtype=torch.bool),
        torch.zeros(0, 2, dtype=torch.int64),
        torch.zeros(0, dtype=torch.int64),
        (),
    )
    batch = stg.collate([item, empty])
    assert net(batch).shape == (2,)
    flipped = stg.collate(
        [stg.GraphItem(x, torch.tensor([True, True, True]), item.edges, item.edge_type, ())]
    )
    assert not torch.allclose(
        net(stg.collate([item])), net(flipped)
    )  # ego vs collaborator weights differ


def test_a_set_without_depth_is_refused_naming_the_dataset(tmp_path):
    ds = tiny_dataset(tmp_path, depth=False)
    with pytest.raises(UserError, match=f"{ds.resolve()}.*no depth images.*--depth"):
        stg.load_graph_set(ds / "cases" / "A" / "train", stg.STGConfig())
