"""ADR / IR / PS metrics and their per-scenario aggregation."""

import math

import pytest
import torch

from mmcd_model.metrics import (
    OVERALL,
    accident_detection_rate,
    format_size,
    imitation_rate,
    metrics_by_scenario,
    package_size_bytes,
)


def test_adr_is_recall_and_ir_is_accuracy():
    pred = torch.tensor([1, 0, 1, 1, 0], dtype=torch.bool)
    y = torch.tensor([1, 1, 0, 1, 0])
    assert accident_detection_rate(pred, y) == pytest.approx(2 / 3)
    assert imitation_rate(pred, y) == pytest.approx(3 / 5)


def test_adr_without_brake_frames_is_nan():
    assert math.isnan(accident_detection_rate(torch.tensor([True, False]), torch.tensor([0, 0])))


def test_package_sizes_of_the_paper():
    assert package_size_bytes(torch.zeros(256)) == 1024
    assert package_size_bytes(torch.zeros(128, 131)) == 128 * 131 * 4 == 67072
    assert package_size_bytes(torch.zeros(128, 131, dtype=torch.float16)) == 128 * 131 * 2
    assert format_size(1024) == "1.0 KiB"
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
