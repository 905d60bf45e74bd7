"""The paper's reported results (MMCD, Tables II–V), for the tables beside ours.

(ADR, IR) per scenario, keyed by our run names (mmcd_model.evaluation.reproduce); `-solo` is the
paper's "Non-Collaborative" block, `STG` and `AML` its baselines, and COOPERNAUT is our
collaborative Case B (the paper: "functionally equivalent to our approach in collaborative
settings under data modality Case B"; its row repeats Case B's numbers). Table III
(aerial-ground collaboration) names its scenarios "Scenario 1–3": overtaking, left turn and
red-light violation with a UAV collaborator (the paper's §IV-C), our `aerial_*` scenarios.
Tables IV and V are the RGB ablations on collaborative Case A, ground vehicles only; their "With"
and "Cross-attention" rows are Table II's Case A. Transcribed from the paper's LaTeX source. The
improvement rows of Tables II and III are not transcribed: they are computed from these rows
(mmcd_model.evaluation.paper_tables.improvement), as ours are.
"""

from __future__ import annotations

from mmcd_data import schema

TABLE_II = {
    "C": {
        "overtaking": (0.9604, 0.8676),
        "left_turn": (0.7329, 0.8122),
        "red_light": (0.6875, 0.8578),
    },
    "D": {
        "overtaking": (0.9288, 0.8381),
        "left_turn": (0.6632, 0.7946),
        "red_light": (0.6607, 0.8262),
    },
    "A": {
        "overtaking": (0.8522, 0.8415),
        "left_turn": (0.5642, 0.7804),
        "red_light": (0.5176, 0.8104),
    },
    "B": {
        "overtaking": (0.8813, 0.8544),
        "left_turn": (0.5071, 0.7696),
        "red_light": (0.5446, 0.8323),
    },
    "A-solo": {
        "overtaking": (0.8179, 0.8169),
        "left_turn": (0.4601, 0.7268),
        "red_light": (0.3125, 0.6756),
    },
    "B-solo": {
        "overtaking": (0.8228, 0.8134),
        "left_turn": (0.4059, 0.7217),
        "red_light": (0.4018, 0.7351),
    },
    "C-solo": {
        "overtaking": (0.8654, 0.8205),
        "left_turn": (0.5576, 0.7483),
        "red_light": (0.5250, 0.7504),
    },
    "STG": {
        "overtaking": (0.9265, 0.8336),
        "left_turn": (0.6070, 0.7670),
        "red_light": (0.6451, 0.7846),
    },
    "AML": {
        "overtaking": (0.8206, 0.8322),
        "left_turn": (0.5000, 0.7600),
        "red_light": (0.4175, 0.7328),
    },
}

TABLE_III = {
    "C": {
        "aerial_overtaking": (0.9658, 0.9024),
        "aerial_left_turn": (0.9000, 0.9462),
        "aerial_red_light": (0.8375, 0.8743),
    },
    "D": {
        "aerial_overtaking": (0.9252, 0.8605),
        "aerial_left_turn": (0.8632, 0.8851),
        "aerial_red_light": (0.7907, 0.8405),
    },
    "A": {
        "aerial_overtaking": (0.8832, 0.8561),
        "aerial_left_turn": (0.8342, 0.8402),
        "aerial_red_light": (0.7676, 0.8143),
    },
    "B": {
        "aerial_overtaking": (0.9033, 0.8703),
        "aerial_left_turn": (0.8543, 0.8617),
        "aerial_red_light": (0.7821, 0.8359),
    },
    "A-solo": {
        "aerial_overtaking": (0.8201, 0.8188),
        "aerial_left_turn": (0.7803, 0.7452),
        "aerial_red_light": (0.6893, 0.7052),
    },
    "B-solo": {
        "aerial_overtaking": (0.8452, 0.8214),
        "aerial_left_turn": (0.7959, 0.7543),
        "aerial_red_light": (0.7028, 0.7469),
    },
    "C-solo": {
        "aerial_overtaking": (0.8788, 0.8421),
        "aerial_left_turn": (0.8167, 0.7738),
        "aerial_red_light": (0.7231, 0.7732),
    },
    "STG": {
        "aerial_overtaking": (0.9087, 0.8621),
        "aerial_left_turn": (0.8410, 0.8809),
        "aerial_red_light": (0.8059, 0.8376),
    },
    "AML": {
        "aerial_overtaking": (0.8333, 0.8229),
        "aerial_left_turn": (0.7889, 0.7704),
        "aerial_red_light": (0.6953, 0.7434),
    },
}

TABLE_IV = {  # self-attention in the RGB encoder, collaborative Case A; "With" is TABLE_II["A"]
    "A-no_self_attention": {
        "overtaking": (0.8319, 0.8345),
        "left_turn": (0.5489, 0.7559),
        "red_light": (0.4853, 0.7778),
    },
}

TABLE_V = {  # the RGB aggregator, collaborative Case A; "Cross-attention" is TABLE_II["A"]
    "A-concat": {
        "overtaking": (0.8367, 0.8379),
        "left_turn": (0.5578, 0.7657),
        "red_light": (0.4986, 0.7851),
    },
}

# PS as the paper prints it (KB; the same in Tables II and III). Solo rows and AML send nothing:
# the paper lists the size of the message the model would send (docs/model.md "Baselines: AML").
PAPER_PS_KB = {
    "C": 66.5,
    "D": 1.0,
    "A": 1.0,
    "B": 65.5,
    "A-solo": 1.0,
    "B-solo": 65.5,
    "C-solo": 66.5,
    "STG": 4.9,
    "AML": 1.0,
}

# The ablation runs' values sit in Tables IV and V; the other runs' in Table II (ground) or III.
_GROUND = TABLE_II | TABLE_IV | TABLE_V


def paper_table(scenario: str) -> dict:
    """The paper's values for a scenario's setting: Table III for the aerial scenarios, else
    Tables II, IV and V."""
    return TABLE_III if scenario in schema.AERIAL_SCENARIOS else _GROUND


def paper_value(run: str, scenario: str, metric: str) -> float | None:
    """The paper's ADR or IR for a run name and scenario; None where the paper has none."""
    pair = paper_table(scenario).get(run, {}).get(scenario)
    return None if pair is None else pair[0 if metric == "adr" else 1]
