"""ADR / IR / PS metrics and their per-scenario aggregation."""

import math

import pytest
import torch

from mmcd_data.report import metrics as data_metrics
from mmcd_model.evaluation.metrics import (
    OVERALL,
    accident_detection_rate,
    format_size,
    imitation_rate,
    metrics_by_scenario,
    predictions,
)
from mmcd_model.training.trainer import chunk_stats


def test_adr_is_recall_and_ir_is_accuracy():
    pred = torch.tensor([1, 0, 1, 1, 0], dtype=torch.bool)
    y = torch.tensor([1, 1, 0, 1, 0])
    assert accident_detection_rate(pred, y) == pytest.approx(2 / 3)
    assert imitation_rate(pred, y) == pytest.approx(3 / 5)


def test_adr_without_brake_frames_is_nan():
    assert math.isnan(accident_detection_rate(torch.tensor([True, False]), torch.tensor([0, 0])))


def test_balanced_accuracy_is_the_mean_recall_of_brake_and_drive_frames():
    pred = [True, False, True, True, False]
    y = [1, 1, 0, 1, 0]  # brake recall 2/3, drive recall 1/2
    assert data_metrics.balanced_accuracy(pred, y) == pytest.approx((2 / 3 + 1 / 2) / 2)
    assert data_metrics.balanced_accuracy([True] * 5, y) == 0.5  # a constant answer
    # on a model's logits, the same number of their decisions (σ(logit) ≥ 0.5: brake)
    logits = torch.tensor([2.0, -1.0, 0.5, 3.0, -0.2])
    assert data_metrics.balanced_accuracy(
        predictions(logits), torch.tensor(y, dtype=torch.float32)
    ) == pytest.approx((2 / 3 + 1 / 2) / 2)


def test_balanced_accuracy_of_one_kind_of_frame_is_its_recall():
    assert data_metrics.balanced_accuracy([False, True, False, False], [0, 0, 0, 0]) == 0.75
    assert data_metrics.balanced_accuracy([True, False], [1, 1]) == 0.5
    assert data_metrics.balanced_accuracy(
        predictions(torch.tensor([-1.0, 1.0, -1.0])), [0] * 3
    ) == (2 / 3)
    assert math.isnan(data_metrics.balanced_accuracy([], []))


def test_rates_from_counts_are_the_rates_of_the_frames():
    """fit's epoch sums `decision_counts` over its chunks and processes: the rates of the sums are
    the rates of all the frames, to the bit."""
    pred = [True, False, True, True, False, True, False]
    y = [1, 1, 0, 1, 0, 0, 1]
    n, n_brake, detected, correct = data_metrics.decision_counts(pred, y)
    assert (n, n_brake, detected, correct) == (7, 4, 2, 3)
    assert data_metrics.adr_of_counts(float(detected), float(n_brake)) == (
        data_metrics.accident_detection_rate(pred, y)
    )
    assert data_metrics.ir_of_counts(float(correct), float(n)) == data_metrics.imitation_rate(
        pred, y
    )
    assert math.isnan(data_metrics.adr_of_counts(0, 0)) and math.isnan(
        data_metrics.ir_of_counts(0, 0)
    )
    # a chunk's row of the epoch's sums: loss × n, then the counts of the logits' decisions
    logits = torch.tensor([1.0, -1.0, 0.5, 2.0, -3.0, 0.1, -0.1])
    row = chunk_stats(torch.tensor(0.5), logits, torch.tensor(y, dtype=torch.float32))
    assert row.tolist() == [3.5, 7, 4, 2, 3]


def test_package_sizes_of_the_paper():
    assert format_size(1024) == "1.0 KiB" and format_size(48) == "48 B"
    assert format_size(67072) == "65.5 KiB"


def test_metrics_by_scenario():
    logits = torch.tensor([3.0, -2.0, 1.0, -1.0, 2.0, -4.0])  # predicted brake: 1 0 1 0 1 0
    y = torch.tensor([1.0, 1.0, 0.0, 0.0, 1.0, 0.0])
    scen = ["overtaking", "overtaking", "left_turn", "left_turn", "red_light", "red_light"]
    m = metrics_by_scenario(logits, y, scen)
    assert set(m) == {"overtaking", "left_turn", "red_light", OVERALL}
    assert m["overtaking"] == {"adr": 0.5, "ir": 0.5, "n": 2, "n_brake": 2}
    assert math.isnan(m["left_turn"]["adr"]) and m["left_turn"]["ir"] == 0.5
    assert m["red_light"]["adr"] == 1.0 and m["red_light"]["ir"] == 1.0
    assert m[OVERALL]["adr"] == pytest.approx(2 / 3) and m[OVERALL]["ir"] == pytest.approx(4 / 6)
    # threshold moves the decision: σ(1.0) ≈ 0.73 < 0.8
    high = metrics_by_scenario(logits, y, scen, threshold=0.8)
    assert high["left_turn"]["ir"] == 1.0


def test_length_mismatch_is_an_error():
    with pytest.raises(ValueError, match="length"):
        metrics_by_scenario(torch.zeros(3), torch.zeros(3), ["a", "b"])
