"""Cross-modal knowledge distillation loss (paper §III-C).

    L_S = (1 − α) · BCE(y, S) + α · t² · KL(softmax(z_T / t) ‖ softmax(z_S / t))

The model emits ONE brake logit z per sample. The paper's two-class formulation is recovered
with the class logits [0, z] (class 0 = drive, class 1 = brake): softmax([0, z] / t) =
[1 − σ(z/t), σ(z/t)], so the temperature-scaled two-class softmax is the sigmoid of z/t, and
BCE on σ(z) is exactly the two-class cross-entropy. The paper writes the distillation term as
the cross-entropy −Σ p_T log p_S; the KL divergence used here differs from it only by the
teacher's entropy, a constant for the student, so the gradients are the same and the loss is 0
when the student matches the teacher. t = 3 and α = 0.5 are the paper's values.

`soft_on = "agree"` (beyond the paper) keeps the soft term only on frames where the teacher's
decision (z_T > 0) is the label's; on the others the frame's whole weight goes to the hard
label. A teacher that sees a hazard through LiDAR brakes for it before and after the expert's
brake window, and on those frames the paper's soft term pulls the student against the label it
is scored on (BENCHMARKS.md, "Why the student stays below Case A"); on the frames where the two
agree the soft term still carries the teacher's confidence.

`weigh_soft = true` (beyond the paper) weighs a brake frame's soft term as its hard term. With
the brake weight on the hard term alone, the soft term (t² = 9 times its scale) counts a brake
frame as much as a drive frame, so that α moves the student's balance of the two classes away
from that of the baseline trained on the hard label alone.

Both switches were scored out of fold and are off in both presets: neither scored above the
paper's loss (BENCHMARKS.md, "Three more ways to distil, out of fold").
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

PAPER_TEMPERATURE = 3.0
PAPER_ALPHA = 0.5
SOFT_ON = ("all", "agree")  # the paper's soft term on every frame, or where teacher and label agree


BrakeWeight = float | torch.Tensor  # one weight for every brake frame, or one per frame (B,)


def bce_loss(
    logits: torch.Tensor,
    targets: torch.Tensor,
    brake_weight: BrakeWeight = 1.0,
    reduction: str = "mean",
) -> torch.Tensor:
    """Binary cross-entropy of brake logits (B,) against 0/1 targets (B,): the batch mean, or
    per frame (`reduction="none"`).

    `brake_weight` scales the loss of brake frames (for 0/1 targets the same as PyTorch's
    `pos_weight`); 1.0 is the paper's plain BCE. A short CPU run on data with few brake frames
    otherwise learns "never brake".
    """
    y = targets.to(logits.dtype)
    weight = frame_weight(targets, brake_weight, logits)
    return F.binary_cross_entropy_with_logits(logits, y, weight=weight, reduction=reduction)


def frame_weight(
    targets: torch.Tensor, brake_weight: BrakeWeight, like: torch.Tensor
) -> torch.Tensor:
    """Each frame's weight: brake_weight on brake frames, 1 on drive frames (dtype and device of
    `like`)."""
    y = targets.to(like.dtype)
    return 1.0 + (torch.as_tensor(brake_weight, dtype=like.dtype, device=like.device) - 1.0) * y


def distillation_kl(
    student_logits: torch.Tensor, teacher_logits: torch.Tensor, t: float, reduction: str = "mean"
) -> torch.Tensor:
    """KL(softmax([0, z_T]/t) ‖ softmax([0, z_S]/t)) for one-logit models: the batch mean, or
    per frame (`reduction="none"`)."""
    zs, zt = student_logits / t, teacher_logits.detach() / t
    # log-probabilities of (brake, drive) via logsigmoid: finite for any logit
    log_ps = torch.stack((F.logsigmoid(zs), F.logsigmoid(-zs)), dim=-1)
    log_pt = torch.stack((F.logsigmoid(zt), F.logsigmoid(-zt)), dim=-1)
    kl = (log_pt.exp() * (log_pt - log_ps)).sum(dim=-1)
    return kl.mean() if reduction == "mean" else kl


def kd_loss(
    student_logits: torch.Tensor,
    teacher_logits: torch.Tensor,
    targets: torch.Tensor,
    t: float = PAPER_TEMPERATURE,
    alpha: float = PAPER_ALPHA,
    brake_weight: BrakeWeight = 1.0,
    soft_on: str = "all",
    weigh_soft: bool = False,
) -> torch.Tensor:
    """(1 − α)·BCE(y, S) + α·t²·KL(p_T ‖ p_S); the teacher is detached (it is frozen).

    `soft_on="agree"`: per frame, (1 − α·m)·BCE + α·m·t²·KL with m = 1 where the teacher's
    decision is the label's and 0 elsewhere, averaged over the batch (module docstring).

    `brake_weight` (one number, or one per frame) weighs brake frames in the hard (BCE) term;
    the soft term is the paper's unless `weigh_soft`, which weighs a brake frame's soft term by
    the same number, so that a frame, not one of its two terms, carries the weight (module
    docstring).
    """
    if t <= 0:
        raise ValueError(f"KD temperature must be positive, got {t}")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"KD alpha must be in [0, 1], got {alpha}")
    if student_logits.shape != teacher_logits.shape or student_logits.shape != targets.shape:
        raise ValueError(
            f"KD loss shapes differ: student {tuple(student_logits.shape)}, "
            f"teacher {tuple(teacher_logits.shape)}, targets {tuple(targets.shape)}"
        )
    if soft_on not in SOFT_ON:
        raise ValueError(f"KD soft_on must be one of {', '.join(SOFT_ON)}, got {soft_on!r}")
    # The paper's loss as each term's batch mean, not through the per-frame path below: the same
    # value, but summed in another order, and this order keeps earlier runs bit-identical.
    if soft_on == "all" and not weigh_soft:
        hard = bce_loss(student_logits, targets, brake_weight)
        soft = distillation_kl(student_logits, teacher_logits, t)
        return (1.0 - alpha) * hard + alpha * t * t * soft
    hard = bce_loss(student_logits, targets, brake_weight, reduction="none")
    soft = distillation_kl(student_logits, teacher_logits, t, reduction="none")
    if weigh_soft:
        soft = soft * frame_weight(targets, brake_weight, soft)
    m = torch.ones_like(hard)
    if soft_on == "agree":
        m = ((teacher_logits.detach() > 0) == (targets > 0.5)).to(hard.dtype)
    return ((1.0 - alpha * m) * hard + alpha * m * t * t * soft).mean()
