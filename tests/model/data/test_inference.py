"""The one eval-mode loop (`mmcd_model.data.inference`) that fit's validation, eval and stress
score through."""

from __future__ import annotations

import pytest
import torch

from mmcd_model.data import inference


class Recorder(torch.nn.Module):
    """Doubles its input; notes the mode and the grad mode each call ran in."""

    def __init__(self):
        super().__init__()
        self.calls: list[tuple[bool, bool]] = []

    def forward(self, batch: dict) -> torch.Tensor:
        self.calls.append((self.training, torch.is_grad_enabled()))
        return batch["x"].double() * 2  # float64: the loop hands back float32


def batches():
    return [{"x": torch.tensor([1, 2]), "name": ["a", "b"]}, {"x": torch.tensor([3])}]


def test_outputs_in_order_as_float32_in_eval_mode_without_grad_mode_restored():
    model = Recorder().train()
    seen = []
    out = inference.predict_batches(
        model, batches(), torch.device("cpu"), each=lambda b, o: seen.append((b["x"], o))
    )
    assert out.dtype == torch.float32 and out.tolist() == [2.0, 4.0, 6.0]
    assert model.calls == [(False, False), (False, False)]
    assert model.training and torch.is_grad_enabled()  # the caller's modes, as they were
    assert [b.tolist() for b, _ in seen] == [[1, 2], [3]]
    assert [o.tolist() for _, o in seen] == [[2.0, 4.0], [6.0]]
    forward = inference.predict_batches(
        model, batches(), torch.device("cpu"), forward=lambda m, b: -m(b)
    )
    assert forward.tolist() == [-2.0, -4.0, -6.0]
    assert inference.predict_batches(model, [], torch.device("cpu")).shape == (0,)


def test_a_failing_step_still_restores_each_models_mode():
    training, evaluating = Recorder().train(), Recorder().eval()

    def step(item):
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        inference.eval_loop([training, evaluating], [1], step)
    assert training.training and not evaluating.training and torch.is_grad_enabled()
