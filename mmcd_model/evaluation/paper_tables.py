"""`reproduce --grid paper` → the layout of the paper's Tables II / III (baselines, the
non-collaborative and collaborative blocks, the improvement row w.r.t. STG) and IV, V (the RGB
ablations), ours beside the paper's (mmcd_model.evaluation.paper_results).

Which table a scenario belongs to follows from the scenario: the ground scenarios make Table II,
the aerial ones (`aerial_*`, a UAV collaborator) Table III; a dataset holding both gets both.
The input is `seeds.aggregate`'s form (one seed or several: mean, std and the per-seed values).
The improvement row is computed from the rows, ours from ours and the paper's from its
transcribed rows, never typed: ADR and IR as the relative gain of MMCD (collaborative Case C)
over STG, PS as STG's message over Case D's (the paper's "4.9X": 4.9 KB against Case D's 1.0 KB,
the MMCD variant that sends RGB features only).
"""

from __future__ import annotations

from mmcd_data import schema
from mmcd_data.report import markdown as md
from mmcd_data.report.missing import MISSING, is_missing
from mmcd_model.evaluation.metrics import format_size
from mmcd_model.evaluation.paper_results import PAPER_PS_KB, paper_value
from mmcd_model.evaluation.seeds import METRICS, OVERALL

# (block, ((row label, run name), ...)) in the paper's order; COOPERNAUT is our collaborative
# Case B.
MAIN_BLOCKS = (
    ("Baselines", (("COOPERNAUT", "B"), ("STG", "STG"), ("AML", "AML"))),
    ("Non-collaborative", (("Case A", "A-solo"), ("Case B", "B-solo"), ("Case C", "C-solo"))),
    (
        "Collaborative",
        (("Case A", "A"), ("Case B (COOPERNAUT)", "B"), ("MMCD (Case C)", "C"), ("Case D", "D")),
    ),
)
ABLATION_TABLES = (
    (
        "Table IV: self-attention in the RGB encoder, collaborative Case A",
        (("With", "A"), ("Without", "A-no_self_attention")),
    ),
    (
        "Table V: cross-attention vs concatenation, collaborative Case A",
        (("Cross-attention", "A"), ("Concatenation", "A-concat")),
    ),
)
SETTINGS = (
    ("Table II: ground vehicles", schema.GROUND_SCENARIOS),
    ("Table III: aerial-ground collaboration", schema.AERIAL_SCENARIOS),
)
STG, MMCD, STUDENT = "STG", "C", "D"  # the runs the improvement row compares


def measured(runs: dict, run: str, scenario: str, metric: str) -> float | None:
    """Our mean of a metric for a run and scenario; None where it was not measured."""
    entry = runs.get(run, {})
    value = (
        entry.get(scenario, {}).get(metric, {}).get("mean") if not entry.get("not_run") else None
    )
    return None if is_missing(value) else value


def improvement(runs: dict, scenarios, paper: bool = False) -> dict:
    """{"ps": STG's PS / Case D's, (scenario, metric): (MMCD − STG) / STG}; None where a row is
    missing. `paper` computes the same from the paper's transcribed rows."""

    def value(run, sc, m):
        return paper_value(run, sc, m) if paper else measured(runs, run, sc, m)

    def ps(run):
        if paper:
            return PAPER_PS_KB.get(run)
        entry = runs.get(run, {})
        return None if entry.get("not_run") else entry.get("ps_bytes_total")

    out = {"ps": ps(STG) / ps(STUDENT) if ps(STG) and ps(STUDENT) else None}
    for sc in scenarios:
        for m in METRICS:
            stg, mmcd = value(STG, sc, m), value(MMCD, sc, m)
            both = not (is_missing(stg) or is_missing(mmcd))
            out[(sc, m)] = (mmcd - stg) / stg if both and stg else None
    return out


def _ours(runs: dict, run: str, sc: str, m: str) -> str:
    stats = runs[run].get(sc, {}).get(m, {})
    if is_missing(stats.get("mean")):
        return MISSING
    seeds = [v for v in stats.get("values", []) if not is_missing(v)]
    return (
        f"{stats['mean']:.4f}" if len(seeds) <= 1 else f"{stats['mean']:.3f} ± {stats['std']:.3f}"
    )


def _cell(runs: dict, run: str, sc: str, m: str, with_paper: bool = True) -> str:
    paper = paper_value(run, sc, m) if with_paper else None
    return _ours(runs, run, sc, m) + ("" if paper is None else f" ({paper:.4f})")


def _ps_cell(runs: dict, run: str) -> str:
    ours = runs[run].get("ps_bytes_total")
    paper = PAPER_PS_KB.get(run)
    return (format_size(ours) if ours else MISSING) + ("" if paper is None else f" ({paper} KB)")


def _mods(case: schema.Case) -> str:
    def names(mods):
        return " + ".join(
            m.replace("rgb", "RGB").replace("lidar", "LiDAR") for m in sorted(mods, reverse=True)
        )

    return f"{names(case.train)} → {names(case.test)}"


def _row(
    runs: dict, label: str, run: str, scenarios, ps: bool = True, with_paper: bool = True
) -> list[str]:
    width = 2 * len(scenarios) + (2 if ps else 0)
    if run not in runs:
        return [label, "not in this grid"] + [MISSING] * (width - 1)
    entry = runs[run]
    if entry.get("not_run"):
        return [label, f"not run: {entry['not_run']}"] + [MISSING] * (width - 1)
    cells = [_mods(schema.case(entry["case"])), _ps_cell(runs, run)] if ps else []
    cells += [_cell(runs, run, sc, m, with_paper) for sc in scenarios for m in METRICS]
    return [label, *cells]


def _percent(v: float | None) -> str:
    return MISSING if v is None else f"{100 * v:+.1f} %"


def _improvement_row(runs: dict, scenarios) -> list[str]:
    ours, paper = improvement(runs, scenarios), improvement(runs, scenarios, paper=True)
    ps = (MISSING if ours["ps"] is None else f"{ours['ps']:.1f}×") + (
        f" ({paper['ps']:.1f}×)" if paper["ps"] else ""
    )
    cells = []
    for sc in scenarios:
        for m in METRICS:
            cell = _percent(ours[(sc, m)])
            cells.append(
                cell + (f" ({_percent(paper[(sc, m)])})" if paper[(sc, m)] is not None else "")
            )
    return ["Improvement (w.r.t. STG)", "MMCD vs STG", ps, *cells]


def _scenario_names(scenarios, aerial: bool) -> list[str]:
    # The paper's Table III calls the aerial scenarios "Scenario 1–3", in the ground order.
    return [
        f"Scenario {schema.AERIAL_SCENARIOS.index(s) + 1} ({s})" if aerial else s for s in scenarios
    ]


def main_table(runs: dict, title: str, scenarios, aerial: bool) -> list[str]:
    names = _scenario_names(scenarios, aerial)
    head = ["Approach", "Train → Test", "PS", *[f"{n} {m.upper()}" for n in names for m in METRICS]]
    rows: list = []
    for block, members in MAIN_BLOCKS:
        rows.append(md.label_row(f"**{block}**", len(head)))
        rows += [_row(runs, label, run, scenarios) for label, run in members]
    rows.append(_improvement_row(runs, scenarios))
    return [f"## {title}", "", *md.table(head, rows)]


def ablation_table(runs: dict, title: str, rows, scenarios, aerial: bool) -> list[str]:
    names = _scenario_names(scenarios, aerial)
    head = ["", *[f"{n} {m.upper()}" for n in names for m in METRICS]]
    # the paper's ablations are on ground vehicles: an aerial table has no paper values
    body = [
        _row(runs, label, run, scenarios, ps=False, with_paper=not aerial) for label, run in rows
    ]
    return [f"## {title}", "", *md.table(head, body)]


# The orderings the paper claims (§IV-B, Tables II–V): (claim, better run, worse run).
ORDERINGS = (
    *(
        (f"collaborative > non-collaborative, Case {x}", x, f"{x}-solo")
        for x in ("A", "B", "C", "D")
    ),
    ("MMCD (Case C) > STG", "C", "STG"),
    ("MMCD (Case C) > AML", "C", "AML"),
    ("MMCD (Case C) > COOPERNAUT (Case B)", "C", "B"),
    ("Case C > Case D (the teacher above its RGB student)", "C", "D"),
    ("Case D > Case A (distillation helps the RGB model)", "D", "A"),
    ("self-attention helps (Case A with > without)", "A", "A-no_self_attention"),
    ("cross-attention > concatenation (Case A)", "A", "A-concat"),
)


def holds_alone(runs: dict, scenarios) -> bool:
    """Whether the data holds these scenarios and no others (one setting alone)."""
    return set(scenarios) == set(data_scenarios(runs))


def setting_value(runs: dict, run: str, scenarios, metric: str, alone: bool) -> float | None:
    """A run's metric over a setting: over all its test frames where the data holds that setting
    `alone`, else the mean of the setting's per-scenario values (None if one is missing)."""
    if alone:
        return measured(runs, run, OVERALL, metric)
    values = [measured(runs, run, sc, metric) for sc in scenarios]
    return None if not values or None in values else sum(values) / len(values)


def orderings(runs: dict, scenarios=None) -> list[tuple[str, str, str]]:
    """(claim, mark, what was measured) for each of ORDERINGS on ADR and IR over a setting's
    `scenarios` (default: all the data holds): ✔ where the better run is at least as good on
    both and better on one, ✘ where it is worse on one, `MISSING` where a run was not measured.
    Computed from the runs, never typed."""
    scenarios = data_scenarios(runs) if scenarios is None else list(scenarios)
    alone = holds_alone(runs, scenarios)
    out = []
    for claim, better, worse in ORDERINGS:
        a = [setting_value(runs, better, scenarios, m, alone) for m in METRICS]
        b = [setting_value(runs, worse, scenarios, m, alone) for m in METRICS]
        if None in a or None in b:
            out.append((claim, MISSING, "not measured"))
            continue
        ok = all(x >= y for x, y in zip(a, b)) and any(x > y for x, y in zip(a, b))
        detail = ", ".join(f"{m.upper()} {x:.3f} vs {y:.3f}" for m, x, y in zip(METRICS, a, b))
        out.append((claim, "✔" if ok else "✘", f"{better} vs {worse}: {detail}"))
    return out


def orderings_section(runs: dict, title: str, scenarios) -> list[str]:
    over = "all test frames" if holds_alone(runs, scenarios) else "the mean over its scenarios"
    lines = [f"## {title}: the paper's orderings as measured ({over})", ""]
    lines += [f"- {mark} {claim} — {detail}" for claim, mark, detail in orderings(runs, scenarios)]
    return lines


def data_scenarios(runs: dict) -> list[str]:
    found = {
        k
        for r in runs.values()
        if not r.get("not_run")
        for k, v in r.items()
        if isinstance(v, dict) and "adr" in v and k != OVERALL
    }
    return sorted(found, key=schema.scenario_sort_key)


def markdown(summary: dict, grid) -> str:
    """results.md of the paper grid: Table II and / or III, then IV and V, for the scenarios the
    data holds (a scenario of neither setting, a source's own, goes with the ground table)."""
    runs = summary["runs"]
    present = data_scenarios(runs)
    seeds = summary.get("seeds", [summary.get("seed")])
    lines = [
        f"# The paper's tables on our data: preset `{summary['preset']}`, "
        f"data `{summary['data']}`, "
        f"seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))}",
        "",
        "Ours, the paper's value in brackets. ADR = recall of brake frames, IR = accuracy over all "
        "test frames, PS = bytes of one collaborator's message as measured (KiB = 1024 B; the "
        "paper's KB); for the non-collaborative rows and AML nothing is sent, PS is the message "
        "the model would send. "
        + ("Several seeds: mean ± population std. " if len(seeds) > 1 else "")
        + "Improvement: MMCD (collaborative Case C) against STG, (MMCD − STG) / STG, and PS as "
        "STG's message over Case D's, computed from the rows above (the paper's, in brackets, "
        "from its rows).",
        "",
    ]
    ground = [s for s in present if s not in schema.AERIAL_SCENARIOS]
    aerial = [s for s in present if s in schema.AERIAL_SCENARIOS]
    for (title, _), scenarios, is_aerial in (
        (SETTINGS[0], ground, False),
        (SETTINGS[1], aerial, True),
    ):
        if not scenarios:
            continue
        lines += main_table(runs, title, scenarios, is_aerial) + [""]
        lines += orderings_section(runs, title.split(":")[0], scenarios) + [""]
        for ablation_title, rows in ABLATION_TABLES:
            suffix = (
                " (aerial data; the paper's ablations are on ground vehicles)" if is_aerial else ""
            )
            lines += ablation_table(runs, ablation_title + suffix, rows, scenarios, is_aerial) + [
                ""
            ]
    paper_ps = summary.get("paper_size_ps_bytes") or {}
    if paper_ps:
        sizes = ", ".join(f"{m} {format_size(b)} ({b} B)" for m, b in paper_ps.items())
        lines += [f"Message size at the paper's model sizes (measured the same way): {sizes}.", ""]
    return "\n".join(lines)
