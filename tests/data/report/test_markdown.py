"""The one Markdown-table writer (mmcd_data.report.markdown): the byte layout every report's
tables share."""

from mmcd_data.report import markdown as md


def test_a_table_is_header_alignment_row_and_rows_of_formatted_cells():
    lines = md.table(["scenario", "ADR", "IR"], [["red_light", "0.500", 3], ["all", "–", None]])
    assert lines == [
        "| scenario | ADR | IR |",
        "|---|---|---|",
        "| red_light | 0.500 | 3 |",
        "| all | – | None |",
    ]
    assert md.text(["a"], [["1"]]) == "| a |\n|---|\n| 1 |"


def test_a_label_row_and_a_short_row_keep_their_layout():
    lines = md.table(["Approach", "PS", "ADR"], [md.label_row("**Baselines**", 3), ["A", "no"]])
    assert lines[2:] == ["| **Baselines** | | |", "| A | no |"]
    assert md.row(["", "x"]) == "|  | x |"  # an empty header cell, as an ablation table's corner
