"""Several seeds of one grid: mean ± std of ADR and IR per run and scenario, the paper's beside.

std is the population standard deviation over the seeds (numpy's default): it describes the
seeds that ran, not an estimate for others.
"""

from __future__ import annotations

import numpy as np

from mmcd_data import schema
from mmcd_data.report import markdown as md
from mmcd_data.report.missing import MISSING, is_missing
from mmcd_model.evaluation.paper_results import paper_value

METRICS = ("adr", "ir")
OVERALL = "overall"
ENTRY_KEYS = (
    "label",
    "case",
    "family",
    "ps_bytes_total",
    "not_run",
)  # an entry's keys that are no scenario


def aggregate(per_seed: dict[int, dict], grid) -> dict:
    """{run: {"label", "case", "family", "ps_bytes_total", scenario | "overall": {metric: {"mean",
    "std", "values"}}}}; a run that did not run in some seed is {"label", "case", "family",
    "not_run": the reason}."""
    runs = {}
    for spec in grid:
        rows = [summary["runs"][spec.name] for summary in per_seed.values()]
        entry = {"label": rows[0]["label"], "case": spec.case, "family": spec.family}
        if reasons := [r["not_run"] for r in rows if r.get("not_run")]:
            runs[spec.name] = entry | {"not_run": reasons[0]}
            continue
        entry["ps_bytes_total"] = rows[0].get("ps_bytes_total")
        scenarios = sorted(
            {sc for r in rows for sc in r["scenarios"]}, key=schema.scenario_sort_key
        )
        for sc in [*scenarios, OVERALL]:
            entry[sc] = {
                m: mean_std(
                    [
                        (r["overall"] if sc == OVERALL else r["scenarios"].get(sc, {})).get(m)
                        for r in rows
                    ]
                )
                for m in METRICS
            }
        runs[spec.name] = entry
    return runs


def mean_std(values: list) -> dict:
    """{"mean", "std", "values"} of the measured values (None when none is)."""
    finite = [float(v) for v in values if not is_missing(v)]
    if not finite:
        return {"mean": None, "std": None, "values": values}
    return {"mean": float(np.mean(finite)), "std": float(np.std(finite)), "values": values}


def _cell(stats: dict, paper: float | None) -> str:
    if stats["mean"] is None:
        return MISSING
    ours = f"{stats['mean']:.3f} ± {stats['std']:.3f}"
    return ours if paper is None else f"{ours} ({paper:.3f})"


def seeds_table(summary: dict, grid) -> str:
    runs = summary["runs"]
    scenarios = sorted(
        {k for r in runs.values() for k in r if k not in (*ENTRY_KEYS, OVERALL)},
        key=schema.scenario_sort_key,
    )
    head = [
        "Approach",
        *[f"{s} {m.upper()}" for s in scenarios for m in METRICS],
        "all ADR",
        "all IR",
    ]
    lines = [
        f"# Results over seeds {', '.join(map(str, summary['seeds']))}: "
        f"preset `{summary['preset']}`, "
        f"grid `{summary['grid']}`, data `{summary['data']}`",
        "",
        "mean ± std over the seeds (population std); in brackets the paper's Table II value "
        "(its non-collaborative block for -solo). Per-seed tables: seed-N/results.md.",
        "",
    ]
    rows = []
    for spec in grid:
        r = runs[spec.name]
        row = [r["label"]]
        if r.get("not_run"):
            rows.append(row + [f"not run: {r['not_run']}"] + [MISSING] * (2 * len(scenarios) + 1))
            continue
        for sc in scenarios:
            row += [
                _cell(
                    r.get(sc, {m: {"mean": None} for m in METRICS})[m],
                    paper_value(spec.name, sc, m),
                )
                for m in METRICS
            ]
        row += [_cell(r[OVERALL][m], None) for m in METRICS]
        rows.append(row)
    return "\n".join(lines + md.table(head, rows)) + "\n"
