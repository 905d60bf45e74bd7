"""The whole MMCD model: build_model, batch contract, masking, messages, overfitting."""

import pytest
import torch

from mmcd_model.nets.config import ModelConfig
from mmcd_model.nets.kd import bce_loss
from mmcd_model.nets.model import BatchError, MMCDModel, build_model

SMALL = dict(
    image_size=32,
    lidar_points=256,
    keypoints=(64, 16),
    lidar_feature_dim=32,
    lidar_neighbors=8,
    mlp_hidden=32,
)


def make_batch(b=2, v=5, size=32, points=256, seed=0, rgb=True, lidar=True):
    g = torch.Generator().manual_seed(seed)
    batch = {
        "brake": (torch.rand(b, generator=g) > 0.5).float(),
        "scenario": ["overtaking"] * b,
        "key": [f"k{i}" for i in range(b)],
    }
    if rgb:
        batch["rgb"] = torch.randn(b, v, 3, size, size, generator=g)
        batch["rgb_mask"] = torch.ones(b, v, dtype=torch.bool)
    if lidar:
        batch["lidar"] = torch.randn(b, v, points, 4, generator=g) * 10
        batch["lidar_mask"] = torch.ones(b, v, dtype=torch.bool)
        tf = torch.eye(4).repeat(b, v, 1, 1)
        tf[:, 1:, :3, 3] = torch.randn(b, v - 1, 3, generator=g) * 20
        batch["lidar_to_ego"] = tf
    return batch


def drop_agent(batch, agent):
    """The same batch with `agent` left out entirely (V − 1 agents)."""
    keep = [
        i
        for i in range(next(t for k, t in batch.items() if k.endswith("_mask")).shape[1])
        if i != agent
    ]
    out = dict(batch)
    for k in ("rgb", "rgb_mask", "lidar", "lidar_mask", "lidar_to_ego"):
        if k in batch:
            out[k] = batch[k][:, keep]
    return out


def mask_agent(batch, agent, sample=None):
    """`agent` marked absent (in one sample or all) and its data made garbage: NaN."""
    out = {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
    rows = slice(None) if sample is None else sample
    for key, mkey in (("rgb", "rgb_mask"), ("lidar", "lidar_mask")):
        if key in out:
            out[mkey][rows, agent] = False
            out[key][rows, agent] = float("nan")
    if "lidar_to_ego" in out:
        out["lidar_to_ego"][rows, agent] = float("nan")
    return out


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.mark.parametrize("rgb,lidar", [(True, True), (True, False), (False, True)])
def test_forward_shapes_for_every_modality_set(rgb, lidar):
    model = build_model(ModelConfig(use_rgb=rgb, use_lidar=lidar, **SMALL)).eval()
    assert (model.rgb is not None, model.lidar is not None) == (rgb, lidar)
    with torch.no_grad():
        assert model(make_batch(b=3, rgb=rgb, lidar=lidar)).shape == (3,)


@pytest.mark.parametrize("aggregator", ["cross_attention", "concat"])
@pytest.mark.parametrize("mode", ["eval", "train"])
def test_masked_collaborator_equals_left_out(aggregator, mode):
    model = build_model(ModelConfig(aggregator=aggregator, **SMALL))
    model.train(mode == "train")
    batch = make_batch(b=3)
    # concat's slots are positional: the last agent can be left out without moving the others
    agent = 2 if aggregator == "cross_attention" else 4
    with torch.no_grad():
        masked = model(mask_agent(batch, agent))
        removed = model(drop_agent(batch, agent))
        full = model(batch)
    assert torch.isfinite(masked).all()
    assert torch.allclose(masked, removed, atol=1e-5)
    assert not torch.allclose(masked, full, atol=1e-4)  # the agent did matter when present


def test_masked_in_one_sample_only_changes_that_sample():
    model = build_model(ModelConfig(**SMALL)).eval()
    batch = make_batch(b=3)
    with torch.no_grad():
        full, one = model(batch), model(mask_agent(batch, 3, sample=1))
        alone = model(
            drop_agent(
                {k: (v[1:2] if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}, 3
            )
        )
    assert torch.allclose(full[[0, 2]], one[[0, 2]], atol=1e-5)
    assert torch.allclose(one[1], alone[0], atol=1e-5)


def test_gradients_stay_finite_with_nan_in_absent_slots():
    model = build_model(ModelConfig(**SMALL)).train()
    batch = mask_agent(make_batch(b=2), 1)
    bce_loss(model(batch), batch["brake"]).backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_no_collaborator_and_non_collaborative_paths():
    collab = build_model(ModelConfig(**SMALL)).eval()
    batch = make_batch(b=2)
    nobody = batch
    for agent in range(1, 5):
        nobody = mask_agent(nobody, agent)
    with torch.no_grad():
        assert torch.allclose(
            collab(nobody),
            collab(drop_agent(drop_agent(drop_agent(drop_agent(batch, 4), 3), 2), 1)),
            atol=1e-5,
        )
    solo = build_model(ModelConfig(collaborative=False, **SMALL)).eval()
    ego_only = drop_agent(drop_agent(drop_agent(drop_agent(batch, 4), 3), 2), 1)
    with torch.no_grad():
        assert solo(ego_only).shape == (2,)
    with pytest.raises(BatchError, match="5 agents.*non-collaborative"):
        solo(batch)


def test_batch_errors():
    model = build_model(ModelConfig(**SMALL))
    batch = make_batch(lidar=False)
    with pytest.raises(BatchError, match="'lidar'"):
        model(batch)
    no_ego = make_batch()
    no_ego["rgb_mask"][0, 0] = False
    with pytest.raises(BatchError, match="ego"):
        model(no_ego)
    bad_mask = make_batch()
    bad_mask["lidar_mask"] = bad_mask["lidar_mask"].float()
    with pytest.raises(BatchError, match="bool"):
        model(bad_mask)


class WatchedBatch(dict):
    """A batch that records every key read from it."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.read = set()

    def __getitem__(self, key):
        self.read.add(key)
        return super().__getitem__(key)

    def __contains__(self, key):
        self.read.add(key)
        return super().__contains__(key)


def test_rgb_only_model_never_touches_lidar_keys():
    student = build_model(ModelConfig(use_lidar=False, **SMALL)).eval()
    batch = WatchedBatch(make_batch())  # LiDAR present, but must not be read
    with torch.no_grad():
        student(batch)
        student.collaborator_message(batch, agent=1)
    assert not any(k.startswith("lidar") for k in batch.read), batch.read


def test_collaborator_message_sizes_and_content():
    cfg = ModelConfig(image_size=32, lidar_points=512, keypoints=(256, 128), lidar_neighbors=8)
    model = build_model(cfg).train()
    batch = make_batch(b=2, points=512)
    msg = model.collaborator_message(batch, agent=2, sample=1)
    assert model.training  # mode restored
    model.eval()
    assert set(msg) == {"rgb", "lidar"}
    assert msg["rgb"].shape == (256,) and msg["rgb"].dtype == torch.float32
    assert msg["lidar"].shape == (128, 131) and msg["lidar"].dtype == torch.float32
    # the paper's message, float32: RGB 1.0 KiB, LiDAR 128 × 131 values; exactly the raw buffers
    assert model.message.layout.encoded_sizes(msg) == {"rgb": 1024, "lidar": 128 * 131 * 4}
    payload = model.message_bytes(msg)
    assert payload == msg["rgb"].numpy().tobytes() + msg["lidar"][:, :128].numpy().tobytes() + (
        msg["lidar"][:, 128:].contiguous().numpy().tobytes()
    )
    with torch.no_grad():  # the message is what the model itself encodes for that agent
        sent = model.lidar.encode_present(batch["lidar"], batch["lidar_mask"])[1, 2]
    assert torch.allclose(msg["lidar"], sent, atol=1e-5)
    with pytest.raises(BatchError, match="agent 3 of sample 0 has no rgb"):
        model.collaborator_message(mask_agent(batch, 3, sample=0), agent=3, sample=0)


def test_ablation_switches_build_different_modules():
    plain = build_model(ModelConfig(self_attention=False, aggregator="concat", **SMALL))
    assert plain.rgb.encoder.attention is None
    assert (
        type(plain.rgb.aggregator).__name__ == "ConcatAggregator"
        and plain.rgb.aggregator.slots == 4
    )
    solo = build_model(ModelConfig(collaborative=False, aggregator="concat", **SMALL))
    assert solo.rgb.aggregator.slots == 0
    full = build_model(ModelConfig(**SMALL))
    assert type(full.rgb.aggregator).__name__ == "CrossAttentionAggregator"
    # a model is rebuilt from its saved config: same parameter names and shapes
    again = build_model(ModelConfig.from_dict(ModelConfig(**SMALL).to_dict()))
    assert {k: v.shape for k, v in again.state_dict().items()} == {
        k: v.shape for k, v in full.state_dict().items()
    }
    assert isinstance(full, MMCDModel)


def test_overfits_one_small_batch():
    model = build_model(ModelConfig(max_agents=2, **SMALL)).train()
    batch = make_batch(b=8, v=2, seed=1)
    batch["brake"] = torch.tensor([1.0, 0, 1, 0, 1, 1, 0, 0])
    batch = mask_agent(batch, 1, sample=3)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for _ in range(20):  # converges in ~15 steps (seeded); eval mode uses the running BN stats
        loss = bce_loss(model(batch), batch["brake"])
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        logits = model(batch)
    assert bce_loss(logits, batch["brake"]).item() < 0.05
    assert torch.equal((logits > 0).float(), batch["brake"])
