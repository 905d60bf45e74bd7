"""A figure that was not measured (None or NaN): one test, one way to print it
(mmcd_data.report.missing)."""

import math

import numpy as np
import pytest

from mmcd_data.report.missing import MISSING, format_figure, is_missing


@pytest.mark.parametrize("value", [None, math.nan, np.float32("nan"), np.float64("nan")])
def test_none_and_every_kind_of_nan_are_missing(value):
    assert is_missing(value)
    assert format_figure(value) == MISSING and format_figure(value, ".4f", missing="") == ""


@pytest.mark.parametrize(
    "value, text", [(0.0, "0.000"), (1, "1.000"), (np.float32(0.25), "0.250"), (math.inf, "inf")]
)
def test_a_measured_figure_is_formatted_even_zero(value, text):
    assert not is_missing(value)
    assert format_figure(value) == text
