"""The two decision metrics of the paper (§IV-A), on plain arrays, shared by the model's
evaluation (`mmcd_model.evaluation.metrics`) and the dataset's learnability probe
(`mmcd_data.probe.learnability`).

- ADR, accident detection rate: recall of the brake frames (predicted brake among frames whose
  label is brake). With no brake frame in the set it is undefined and reported as NaN (never 0
  or 1, which would read as a measured result); a JSON writer should turn NaN into null.
- IR, imitation rate: accuracy of the brake decision over all frames; NaN for an empty set.
- Balanced accuracy (not a paper metric): the mean recall of the two kinds of frame, brake and
  drive; the validation score of fit and the probes' cross-validation score.
- The same rates from counts (`adr_of_counts`, `ir_of_counts`), for a caller that sums the counts
  of its batches, as fit's epoch does over its processes (`decision_counts` gives a batch's).
- The Wilson score interval of a rate (k of n): how far a rate measured on few trials may be
  from the true one, for `mmcd-model drive`'s success, collision and timeout rates.

Inputs are anything `numpy.asarray` takes: bool / 0-1 arrays, lists, CPU torch tensors.
"""

from __future__ import annotations

import math

import numpy as np


def decision_counts(predicted, targets) -> tuple[int, int, int, int]:
    """(frames, brake frames, brake frames predicted brake, frames predicted right): what ADR and
    IR are made of, so that counts summed over batches give the rates of the whole set."""
    brake = np.asarray(targets).astype(bool).ravel()
    said = np.asarray(predicted).astype(bool).ravel()
    return brake.size, int(brake.sum()), int((said & brake).sum()), int((said == brake).sum())


def adr_of_counts(detected, n_brake) -> float:
    """ADR from counts: detected brake frames over brake frames; NaN when there is none."""
    return detected / n_brake if n_brake else math.nan


def ir_of_counts(correct, n) -> float:
    """IR from counts: frames predicted right over frames; NaN for an empty set."""
    return correct / n if n else math.nan


def accident_detection_rate(predicted, targets) -> float:
    """ADR: recall of brake frames; NaN when there is no brake frame."""
    _, n_brake, detected, _ = decision_counts(predicted, targets)
    return adr_of_counts(detected, n_brake)


def imitation_rate(predicted, targets) -> float:
    """IR: accuracy of the brake decision; NaN for an empty set."""
    n, _, _, correct = decision_counts(predicted, targets)
    return ir_of_counts(correct, n)


def balanced_accuracy(predicted, targets) -> float:
    """Mean of ADR and the drive frames' recall: 0.5 for any constant answer, so neither "always
    brake" nor "never brake" beats a decision that separates the two (what scikit-learn's
    `class_weight="balanced"` optimises).

    With frames of one kind only (a validation split of a few trials can have no brake frame)
    it is the recall of the kind present, so a score still ranks epochs; NaN for an empty set.
    """
    brake = np.asarray(targets).astype(bool).ravel()
    hit = np.asarray(predicted).astype(bool).ravel() == brake
    recalls = [float(hit[kind].mean()) for kind in (brake, ~brake) if kind.any()]
    return sum(recalls) / len(recalls) if recalls else math.nan


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval (Wilson 1927) of the rate k / n, 95 % at the default z.

    Unlike the normal approximation p ± z·√(p(1−p)/n) it stays within [0, 1] and is not empty at
    k = 0 or k = n: 0 of 10 gives (0, 0.278), not (0, 0). NaN for both ends when n = 0 (no rate
    was measured)."""
    if not 0 <= k <= n:
        raise ValueError(f"a rate needs 0 ≤ k ≤ n, got k = {k}, n = {n}")
    if n == 0:
        return math.nan, math.nan
    p, z2 = k / n, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    # at k = 0 (k = n) the lower (upper) end is 0 (1) exactly; rounding would leave ±1e-17
    return (0.0 if k == 0 else centre - half), (1.0 if k == n else centre + half)
