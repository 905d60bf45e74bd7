"""Shapes and behaviour of the RGB and LiDAR modules (paper §III-B.1, §III-B.2)."""

import math

import pytest
import torch

from mmcd_model.nets.lidar import (
    KeypointFusion,
    PointEncoder,
    PointTransformerBlock,
    TransitionDown,
    farthest_point_sample,
    to_ego_frame,
)
from mmcd_model.nets.rgb import (
    ConcatAggregator,
    CrossAttentionAggregator,
    RGBEncoder,
    SpatialSelfAttention,
)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.mark.parametrize(
    "shape,attention", [((32, 32), True), ((64, 64), True), ((96, 96), False), ((96, 128), True)]
)
def test_rgb_encoder_shapes(shape, attention):
    enc = RGBEncoder(shape, 256, self_attention=attention, heads=4).eval()
    assert (enc.attention is not None) == attention
    with torch.no_grad():
        assert enc(torch.randn(3, 3, *shape)).shape == (3, 256)


def test_rgb_encoder_refuses_other_image_size():
    enc = RGBEncoder((64, 64), 256, self_attention=True, heads=4)
    with pytest.raises(ValueError, match="64×64"):
        enc(torch.randn(1, 3, 96, 96))


def test_self_attention_keeps_shape_and_mixes_positions():
    attn = SpatialSelfAttention(16, 4, heads=2).eval()
    x = torch.randn(2, 16, 2, 2)
    y = attn(x)
    assert y.shape == x.shape
    x2 = x.clone()
    x2[:, :, 1, 1] += 5.0  # change one position: attention carries it to the others
    assert not torch.allclose(attn(x2)[:, :, 0, 0], y[:, :, 0, 0])


def test_cross_attention_is_the_papers_formula():
    agg = CrossAttentionAggregator(8, 6)
    f_ego, f_col = torch.randn(2, 8), torch.randn(2, 3, 8)
    mask = torch.tensor([[True, False, True], [True, True, True]])
    got = agg(f_ego, f_col, mask)
    for b in range(2):
        q, k, v = agg.w_q(f_ego[b]), agg.w_k(f_col[b]), agg.w_v(f_col[b])
        present = mask[b]
        a = torch.softmax(k[present] @ q / math.sqrt(6), dim=0)
        f_agg = a @ v[present]
        want = agg.w_ego(f_ego[b]) + agg.w_agg(f_agg)
        assert torch.allclose(got[b], want, atol=1e-6)


@pytest.mark.parametrize("aggregator", [CrossAttentionAggregator(8, 8), ConcatAggregator(8, 3)])
def test_no_collaborator_is_the_ego_path(aggregator):
    f_ego = torch.randn(2, 8)
    nobody = aggregator(
        f_ego, torch.randn(2, 3, 8) * float("nan"), torch.zeros(2, 3, dtype=torch.bool)
    )
    empty = aggregator(f_ego, torch.zeros(2, 0, 8), torch.zeros(2, 0, dtype=torch.bool))
    assert torch.isfinite(nobody).all()
    assert torch.allclose(nobody, empty, atol=1e-6)
    if isinstance(aggregator, CrossAttentionAggregator):
        assert torch.allclose(nobody, aggregator.w_ego(f_ego), atol=1e-6)


def test_concat_aggregator_slots():
    agg = ConcatAggregator(4, 2)
    f_ego, f_col = torch.randn(1, 4), torch.randn(1, 2, 4)
    both = agg(f_ego, f_col, torch.tensor([[True, True]]))
    want = agg.project(torch.cat((f_ego, f_col.reshape(1, 8)), dim=1))
    assert torch.allclose(both, want, atol=1e-6)
    with pytest.raises(ValueError, match="2 slots"):
        agg(f_ego, torch.randn(1, 3, 4), torch.ones(1, 3, dtype=torch.bool))


def test_farthest_point_sample_on_a_line():
    xyz = torch.zeros(1, 10, 3)
    xyz[0, :, 0] = torch.arange(10.0)
    idx = farthest_point_sample(xyz, 3)
    assert idx[0, :2].tolist() == [0, 9]
    assert idx[0, 2].item() in (4, 5)
    many = farthest_point_sample(torch.randn(2, 100, 3), 40)
    assert all(len(set(row.tolist())) == 40 for row in many)
    cloud = torch.randn(2, 100, 3)
    assert torch.equal(farthest_point_sample(cloud, 40), farthest_point_sample(cloud.clone(), 40))


def test_point_modules_shapes():
    xyz, feats = torch.randn(3, 200, 3), torch.randn(3, 200, 8)
    c, f = TransitionDown(8, 16, samples=50, neighbours=8)(xyz, feats)
    assert c.shape == (3, 50, 3) and f.shape == (3, 50, 16)
    assert PointTransformerBlock(16, 8)(c, f).shape == (3, 50, 16)
    enc = PointEncoder(32, (64, 16), neighbours=8)
    msg = enc(torch.randn(2, 256, 4))
    assert msg.shape == (2, 16, 32 + 3)
    # the message's xyz are points of the cloud (keypoints are sampled, not invented)
    cloud = torch.randn(1, 256, 4)
    kp_xyz = enc(cloud)[0, :, 32:]
    exact = "donot_use_mm_for_euclid_dist"
    assert torch.cdist(kp_xyz, cloud[0, :, :3], compute_mode=exact).min(dim=1).values.max() < 1e-6
    with pytest.raises(ValueError, match="cannot give 16 keypoints"):
        enc(torch.randn(1, 10, 4))


def test_point_transformer_ignores_invalid_points():
    block = PointTransformerBlock(8, 4)
    xyz, feats = torch.randn(1, 20, 3), torch.randn(1, 20, 8)
    valid = torch.ones(1, 20, dtype=torch.bool)
    valid[0, 12:] = False
    masked = block(xyz, feats, valid)[0, :12]
    alone = block(xyz[:, :12], feats[:, :12])[0]
    assert torch.allclose(masked, alone, atol=1e-5)
    few = valid.clone()
    few[0, 3:] = False  # 3 valid points, fewer than k = 4: still only valid neighbours
    assert torch.allclose(
        block(xyz, feats, few)[0, :3], block(xyz[:, :3], feats[:, :3])[0], atol=1e-5
    )


def test_to_ego_frame():
    yaw = math.pi / 2  # collaborator facing +y of the ego, 10 m ahead
    t = torch.eye(4)
    t[:2, :2] = torch.tensor([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    t[:3, 3] = torch.tensor([10.0, 0.0, 0.5])
    xyz = torch.tensor([[[[1.0, 0.0, 0.0], [0.0, 2.0, 1.0]]]])  # (1, 1, 2, 3)
    got = to_ego_frame(xyz, t.view(1, 1, 4, 4))
    assert torch.allclose(got, torch.tensor([[[[10.0, 1.0, 0.5], [8.0, 0.0, 1.5]]]]), atol=1e-6)


def test_fusion_moves_collaborator_keypoints_and_excludes_absent():
    fusion = KeypointFusion(8, 4)
    messages = torch.randn(2, 3, 16, 11)
    eye = torch.eye(4).expand(2, 3, 4, 4).clone()
    mask = torch.ones(2, 3, dtype=torch.bool)
    base = fusion(messages, mask, eye)
    assert base.shape == (2, 8)
    moved = eye.clone()
    moved[:, 1, :3, 3] = torch.tensor([30.0, -4.0, 0.0])
    assert not torch.allclose(fusion(messages, mask, moved), base)
    mask[:, 2] = False
    nan_tf = eye.clone()
    nan_tf[:, 2] = float("nan")
    absent = fusion(messages, mask, nan_tf)
    assert torch.allclose(absent, fusion(messages[:, :2], mask[:, :2], eye[:, :2]), atol=1e-5)
