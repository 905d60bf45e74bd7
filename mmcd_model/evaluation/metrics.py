"""Evaluation metrics of the paper (§IV-A): ADR, IR and PS, overall and per scenario.

- ADR, accident detection rate: recall of the brake frames; NaN without a brake frame.
- IR, imitation rate: accuracy of the brake decision over all frames. Both live in
  `mmcd_data.report.metrics` (the dataset's learnability probe uses them too) and are re-exported
  here. The balanced accuracy of fit's validation score lives there too and is not re-exported:
  like them it takes decisions, so a caller with logits decides first (`predictions`).
- PS, package size: bytes of the message one collaborator sends, as the link's codec writes them
  (`MMCDModel.message_bytes`, `mmcd_model.nets.message`): payload only, no container header.
  The paper's message is float32: RGB 256 values = 1024 B = 1.0 KiB; LiDAR 128 × (128 + 3) =
  67072 B = 65.5 KiB. The paper's "KB" are these 1024-byte units (65.5 KB = 67072 B).

A frame is predicted "brake" when σ(logit) ≥ threshold (0.5: logit ≥ 0).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from mmcd_data.report.metrics import accident_detection_rate, imitation_rate

__all__ = [
    "OVERALL",
    "accident_detection_rate",
    "format_size",
    "imitation_rate",
    "metrics_by_scenario",
    "predictions",
]

OVERALL = "all"  # key of the all-scenarios row in metrics_by_scenario


def predictions(logits: torch.Tensor, threshold: float = 0.5) -> torch.Tensor:
    """Bool (B,): brake predicted where σ(logit) ≥ threshold."""
    if not 0.0 < threshold < 1.0:
        raise ValueError(f"threshold must be in (0, 1), got {threshold}")
    return torch.sigmoid(logits.detach().float()) >= threshold


def format_size(n_bytes: int) -> str:
    """48 → '48 B', 1024 → '1.0 KiB', 67072 → '65.5 KiB' (the paper's KB): a compact message
    below 1 KiB keeps its bytes, where one decimal of KiB would read 0.0."""
    if n_bytes < 1024:
        return f"{n_bytes} B"
    return f"{n_bytes / 1024:.1f} KiB"


def _row(predicted: torch.Tensor, targets: torch.Tensor) -> dict:
    return {
        "adr": accident_detection_rate(predicted, targets),
        "ir": imitation_rate(predicted, targets),
        "n": int(targets.numel()),
        "n_brake": int(targets.bool().sum()),
    }


def metrics_by_scenario(
    logits: torch.Tensor, targets: torch.Tensor, scenarios: Sequence[str], threshold: float = 0.5
) -> dict[str, dict]:
    """{scenario: {"adr", "ir", "n", "n_brake"}, ..., "all": {...}} over frames (B,)."""
    if not (logits.shape[0] == targets.shape[0] == len(scenarios)):
        raise ValueError(
            f"metrics inputs differ in length: {logits.shape[0]} logits, "
            f"{targets.shape[0]} targets, {len(scenarios)} scenarios"
        )
    if OVERALL in scenarios:
        raise ValueError(f"scenario name {OVERALL!r} is reserved for the overall row")
    predicted = predictions(logits, threshold)
    targets = targets.detach().cpu()
    predicted = predicted.cpu()
    result = {}
    for name in sorted(set(scenarios)):
        sel = torch.tensor([s == name for s in scenarios], dtype=torch.bool)
        result[name] = _row(predicted[sel], targets[sel])
    result[OVERALL] = _row(predicted, targets)
    return result
