"""`results.png`: ADR and IR per approach and scenario, ours beside the paper's, drawn from
`results.json` (what `reproduce` wrote, one seed or several).

One panel per (metric, scenario); per approach two bars, ours and the paper's (where the paper
reports the row); with several seeds ours is the mean with the population std as an error bar.
A run that was not run, or a value not measured (ADR of a set without brake frames), has no bar.
"""

from __future__ import annotations

import json
from pathlib import Path

from mmcd_data import schema
from mmcd_data.io.atomic import atomic_path
from mmcd_data.report.missing import is_missing
from mmcd_model.evaluation.paper_results import paper_value
from mmcd_model.evaluation.seeds import METRICS

FIGURE = "results.png"


def series(summary: dict) -> dict[str, dict]:
    """{run: {"label", (scenario, metric): (mean, std or None)}} from a results.json of one seed
    (`runs.NAME.scenarios`) or of several (`runs.NAME.SCENARIO.METRIC.{mean, std, values}`)."""
    out = {}
    for name, run in summary["runs"].items():
        if run.get("not_run"):
            continue
        entry = {"label": run["label"]}
        if "scenarios" in run:  # one seed
            for sc, m in run["scenarios"].items():
                for metric in METRICS:
                    entry[(sc, metric)] = (m.get(metric), None)
        else:
            for sc, m in run.items():
                if isinstance(m, dict) and "adr" in m and sc != "overall":
                    for metric in METRICS:
                        stats = m[metric]
                        seeds = [v for v in stats.get("values", []) if not is_missing(v)]
                        entry[(sc, metric)] = (
                            stats.get("mean"),
                            stats.get("std") if len(seeds) > 1 else None,
                        )
        out[name] = entry
    return out


def write(results_json: Path, png: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    summary = json.loads(Path(results_json).read_text())
    runs = series(summary)
    scenarios = sorted(
        {sc for r in runs.values() for sc, _ in (k for k in r if isinstance(k, tuple))},
        key=schema.scenario_sort_key,
    )
    names = [
        n for n in summary.get("run_order", sorted(runs)) if n in runs
    ]  # the grid's order (JSON keys are sorted)
    cols = max(1, len(scenarios))
    fig, axes = plt.subplots(
        len(METRICS),
        cols,
        figsize=(max(6.0, 0.55 * len(names) * cols + 2), 6.5),
        dpi=100,
        squeeze=False,
    )
    x = list(range(len(names)))
    for i, metric in enumerate(METRICS):
        for j, sc in enumerate(scenarios):
            ax = axes[i][j]
            ours = [runs[n].get((sc, metric), (None, None)) for n in names]
            mean = [v if not is_missing(v) else float("nan") for v, _ in ours]
            err = [s if not is_missing(s) else 0.0 for _, s in ours]
            paper = [paper_value(n, sc, metric) for n in names]
            ax.bar(
                [k - 0.2 for k in x],
                mean,
                0.4,
                yerr=err if any(err) else None,
                capsize=2,
                label="ours",
            )
            ax.bar(
                [k + 0.2 for k in x],
                [p if p is not None else float("nan") for p in paper],
                0.4,
                color="0.65",
                label="paper",
            )
            ax.set_ylim(0, 1)
            ax.set_title(f"{sc} {metric.upper()}", fontsize=9)
            ax.set_xticks(
                x,
                [runs[n]["label"] if len(names) < 5 else n for n in names],
                rotation=60,
                ha="right",
                fontsize=7,
            )
            ax.grid(axis="y", alpha=0.3)
    axes[0][0].legend(fontsize=7)
    seeds = summary.get("seeds", [summary.get("seed")])
    fig.suptitle(
        f"ADR and IR: ours (seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))}) "
        f"and the paper's; grid {summary.get('grid')}",
        fontsize=10,
    )
    fig.tight_layout()
    with atomic_path(png) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return Path(png)
