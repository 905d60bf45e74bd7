"""KD loss of paper §III-C against a hand computation with the two class logits [0, z]."""

import math

import pytest
import torch

from mmcd_model.nets.kd import bce_loss, kd_loss


def softmax2(z0: float, z1: float) -> tuple[float, float]:
    e0, e1 = math.exp(z0), math.exp(z1)
    return e0 / (e0 + e1), e1 / (e0 + e1)


def hand_kd(zs, zt, y, t, alpha):
    bce, kl = 0.0, 0.0
    for s, te, label in zip(zs, zt, y):
        p = 1 / (1 + math.exp(-s))
        bce += -(label * math.log(p) + (1 - label) * math.log(1 - p))
        ps = softmax2(0.0, s / t)
        pt = softmax2(0.0, te / t)
        kl += sum(a * math.log(a / b) for a, b in zip(pt, ps))
    n = len(zs)
    return (1 - alpha) * bce / n + alpha * t * t * kl / n


@pytest.mark.parametrize("t,alpha", [(3.0, 0.5), (1.0, 0.2), (5.0, 1.0)])
def test_kd_loss_matches_hand_computation(t, alpha):
    zs = [2.0, -1.5, 0.3, 4.0]
    zt = [1.0, -3.0, 2.5, -0.5]
    y = [1.0, 0.0, 1.0, 0.0]
    got = kd_loss(torch.tensor(zs), torch.tensor(zt), torch.tensor(y), t=t, alpha=alpha)
    assert got.item() == pytest.approx(hand_kd(zs, zt, y, t, alpha), rel=1e-5)


def test_kd_term_vanishes_when_student_matches_teacher():
    z = torch.tensor([0.7, -2.0, 3.0])
    y = torch.tensor([1.0, 0.0, 1.0])
    only_kd = kd_loss(z, z.clone(), y, t=3.0, alpha=1.0)
    assert only_kd.item() == pytest.approx(0.0, abs=1e-7)


def test_teacher_gets_no_gradient_and_student_does():
    zs = torch.tensor([0.5, -0.5], requires_grad=True)
    zt = torch.tensor([2.0, -2.0], requires_grad=True)
    kd_loss(zs, zt, torch.tensor([1.0, 0.0])).backward()
    assert zt.grad is None
    assert zs.grad is not None and zs.grad.abs().sum() > 0


def test_bad_arguments():
    z = torch.zeros(3)
    with pytest.raises(ValueError, match="shapes"):
        kd_loss(z, torch.zeros(2), z)
    with pytest.raises(ValueError, match="temperature"):
        kd_loss(z, z, z, t=0.0)
    with pytest.raises(ValueError, match="alpha"):
        kd_loss(z, z, z, alpha=1.5)


def test_brake_weight_scales_only_the_hard_term_of_brake_frames():
    s = torch.tensor([0.3, -1.2, 2.0])
    te = torch.tensor([1.0, -0.5, 0.7])
    y = torch.tensor([1.0, 0.0, 1.0])
    w, t, a = 4.0, 3.0, 0.5
    sig = torch.sigmoid(s)
    hard = -(w * y * torch.log(sig) + (1 - y) * torch.log(1 - sig)).mean()
    soft = kd_loss(s, te, y, t, alpha=1.0) / (t * t)  # α = 1 isolates the (unweighted) soft term
    expected = (1 - a) * hard + a * t * t * soft
    assert torch.allclose(kd_loss(s, te, y, t, a, brake_weight=w), expected, atol=1e-6)
    assert torch.allclose(
        kd_loss(s, te, y, t, 1.0, brake_weight=w), kd_loss(s, te, y, t, 1.0), atol=1e-7
    )


def test_weigh_soft_weighs_a_brake_frames_soft_term_as_its_hard_term():
    s = torch.tensor([0.3, -1.2, 2.0])
    te = torch.tensor([1.0, -0.5, 0.7])
    y = torch.tensor([1.0, 0.0, 1.0])
    w, t, a = 4.0, 3.0, 0.5
    frame = torch.tensor([w, 1.0, w])  # brake, drive, brake
    hard = bce_loss(s, y, w, reduction="none")
    soft = torch.stack(
        [kd_loss(s[i : i + 1], te[i : i + 1], y[i : i + 1], t, 1.0) for i in range(3)]
    )
    expected = ((1 - a) * hard + a * frame * soft).mean()  # soft already holds t² · KL
    got = kd_loss(s, te, y, t, a, brake_weight=w, weigh_soft=True)
    assert torch.allclose(got, expected, atol=1e-6)
    assert not torch.allclose(got, kd_loss(s, te, y, t, a, brake_weight=w), atol=1e-3)
    # with weight 1 it is the paper's loss
    assert torch.allclose(
        kd_loss(s, te, y, t, a, weigh_soft=True), kd_loss(s, te, y, t, a), atol=1e-7
    )


def test_a_weight_per_frame_weighs_each_brake_frame_by_its_own():
    """One weight per frame (brake_weight = "balanced_per_scenario") is each brake frame's own
    pos_weight: the same loss as weighing frame by frame with that frame's number."""
    s = torch.tensor([0.3, -1.2, 2.0, -0.4])
    y = torch.tensor([1.0, 0.0, 1.0, 1.0])
    w = torch.tensor([4.0, 4.0, 2.0, 1.5])
    one_by_one = torch.stack(
        [bce_loss(s[i : i + 1], y[i : i + 1], float(w[i])) for i in range(4)]
    ).mean()
    assert torch.allclose(bce_loss(s, y, w), one_by_one, atol=1e-7)
    assert torch.allclose(bce_loss(s, y, torch.full((4,), 2.0)), bce_loss(s, y, 2.0), atol=1e-7)


def test_soft_term_only_where_the_teacher_agrees_with_the_label():
    """soft_on="agree": a frame whose teacher decides against its label is trained on the hard
    label alone, with the frame's whole weight; the others as the paper's loss, frame by frame."""
    zs = [2.0, -1.5, 0.3, 4.0]
    zt = [1.0, 3.0, -2.5, -0.5]  # agrees, disagrees, disagrees, agrees
    y = [1.0, 0.0, 1.0, 0.0]
    t, a = 3.0, 0.5
    got = kd_loss(torch.tensor(zs), torch.tensor(zt), torch.tensor(y), t, a, soft_on="agree")
    agreeing = [hand_kd([zs[i]], [zt[i]], [y[i]], t, a) for i in (0, 3)]
    against = [hand_kd([zs[i]], [zt[i]], [y[i]], t, 0.0) for i in (1, 2)]
    assert got.item() == pytest.approx(sum(agreeing + against) / 4, rel=1e-5)
    # where every frame agrees it is the paper's loss
    agree = torch.tensor([1.0, -3.0, 2.5, -0.5])
    assert torch.allclose(
        kd_loss(torch.tensor(zs), agree, torch.tensor(y), t, a, soft_on="agree"),
        kd_loss(torch.tensor(zs), agree, torch.tensor(y), t, a),
        atol=1e-7,
    )
    with pytest.raises(ValueError, match="soft_on"):
        kd_loss(torch.tensor(zs), agree, torch.tensor(y), soft_on="some")
