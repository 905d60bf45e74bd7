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


def test_a_card_section_written_with_the_earlier_em_dash_reads_back_as_not_measured():
    from mmcd_data.probe import card_section

    result = {
        "seed": 0,
        "case": "C",
        "scenarios": {},
        "all": {
            "test": {"frames": 4, "brake_frames": 0, "drive_share": None},
            "probes": {p: {"adr": None, "ir": 0.5} for p in card_section.COLUMNS},
        },
    }
    section = card_section.render(result)
    assert f"| {MISSING} / 0.500 |" in section and "—" not in section
    for text in (section, section.replace(MISSING, "—")):
        row = card_section.parse("# card\n\n" + text)[card_section.ALL_ROW]
        assert row["drive_share"] is None and row["oracle"] == {"adr": None, "ir": 0.5}
