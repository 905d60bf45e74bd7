"""The paper's reported results (MMCD, Table II: ground vehicles), for the tables beside ours.

(ADR, IR) per scenario, keyed by our run names (mmcd_model.reproduce); `-solo` is the paper's
"Non-Collaborative" block. Transcribed from the paper's LaTeX source.
"""

from __future__ import annotations

TABLE_II = {
    "C": {"overtaking": (0.9604, 0.8676), "left_turn": (0.7329, 0.8122), "red_light": (0.6875, 0.8578)},
    "D": {"overtaking": (0.9288, 0.8381), "left_turn": (0.6632, 0.7946), "red_light": (0.6607, 0.8262)},
    "A": {"overtaking": (0.8522, 0.8415), "left_turn": (0.5642, 0.7804), "red_light": (0.5176, 0.8104)},
    "B": {"overtaking": (0.8813, 0.8544), "left_turn": (0.5071, 0.7696), "red_light": (0.5446, 0.8323)},
    "A-solo": {"overtaking": (0.8179, 0.8169), "left_turn": (0.4601, 0.7268), "red_light": (0.3125, 0.6756)},
    "B-solo": {"overtaking": (0.8228, 0.8134), "left_turn": (0.4059, 0.7217), "red_light": (0.4018, 0.7351)},
    "C-solo": {"overtaking": (0.8654, 0.8205), "left_turn": (0.5576, 0.7483), "red_light": (0.5250, 0.7504)},
}


def paper_value(run: str, scenario: str, metric: str) -> float | None:
    """The paper's ADR or IR for a run name and scenario; None where the paper has none."""
    pair = TABLE_II.get(run, {}).get(scenario)
    return None if pair is None else pair[0 if metric == "adr" else 1]
