"""Does the open-loop ranking of a grid's models predict how they drive? (docs/model.md §12)

    python bench/open_vs_closed.py RUNS

RUNS is a `mmcd-model reproduce` folder that drove (`--drive-trials` > 0): one seed's
(`RUNS/results.json`) or several (`RUNS/seed-N/results.json`). Per scenario and over all, for
every row that drove, pooled over the seeds:

- open loop, from each run's `metrics.json` (the mean over the seeds): ADR, IR and balanced
  accuracy (the mean of the brake and the drive frames' recall, from ADR, IR and the frame
  counts);
- closed loop, from each seed's `drive.json`: the accident-prone episodes' collision and
  timeout rates, their failure rate (collision or timeout), the normal episodes' failure rate,
  and the time to clear over the expert's.

Then per scenario the Kendall τ between the ranking by each open-loop score (higher is better)
and the ranking by the failure rate over all episodes (lower is better): 1 when the open loop
orders the models exactly as driving does, −1 when exactly the reverse; ties count as neither
(τ-a over the pairs). Prints the tables and ends with one JSON line.
"""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path

import harness  # a sibling in bench/

from mmcd_data import schema
from mmcd_data.report.missing import format_figure

OPEN = ("adr", "ir", "balanced")
ALL = "all"


def balanced(m: dict) -> float | None:
    """(ADR + drive-frame recall) / 2 from a metrics entry's ADR, IR and counts."""
    n, brake = m.get("n"), m.get("n_brake")
    if m.get("adr") is None or m.get("ir") is None or not n or not brake or brake == n:
        return None
    drive_recall = (m["ir"] * n - m["adr"] * brake) / (n - brake)
    return (m["adr"] + drive_recall) / 2


def seed_folders(runs: Path) -> list[Path]:
    seeds = sorted(runs.glob("seed-*/results.json"))
    return [p.parent for p in seeds] or [runs]


def kendall(a: list[float], b: list[float]) -> float | None:
    """τ-a of two score lists (same order of items): concordant minus discordant pairs over all
    pairs; a pair tied in either list counts as neither."""
    pairs = list(itertools.combinations(range(len(a)), 2))
    if not pairs:
        return None
    s = sum(
        (1 if (a[i] - a[j]) * (b[i] - b[j]) > 0 else -1 if (a[i] - a[j]) * (b[i] - b[j]) < 0 else 0)
        for i, j in pairs
    )
    return s / len(pairs)


def collect(runs: Path) -> tuple[dict, dict, list[str]]:
    """Per run name: open-loop scores per scenario (lists over the seeds), and the closed-loop
    episodes (pooled); the run names in the grid's order."""
    open_loop: dict = {}
    episodes: dict = {}
    order: list[str] = []
    for folder in seed_folders(runs):
        results = json.loads((folder / "results.json").read_text())
        drive = results.get("drive") or {}
        if "json" not in drive:
            raise SystemExit(f"{folder}: no closed loop in results.json ({drive.get('skipped')})")
        driven = json.loads(Path(drive["json"]).read_text())
        for e in driven["episodes"]:
            name = drive["labels"][e["policy"]]
            if name in results["runs"]:
                episodes.setdefault(name, []).append(e)
        for name in results["run_order"]:
            run = results["runs"][name]
            if name not in drive["labels"].values() or "scenarios" not in run:
                continue
            if name not in order:
                order.append(name)
            for scenario, m in [*run["scenarios"].items(), (ALL, _overall(run))]:
                scores = open_loop.setdefault(name, {}).setdefault(scenario, {k: [] for k in OPEN})
                scores["adr"].append(m.get("adr"))
                scores["ir"].append(m.get("ir"))
                scores["balanced"].append(balanced(m))
    return open_loop, episodes, order


def _overall(run: dict) -> dict:
    frames = run["scenarios"].values()
    return {
        **run["overall"],
        "n": sum(m["n"] for m in frames),
        "n_brake": sum(m["n_brake"] for m in frames),
    }


def _mean(values: list) -> float | None:
    finite = [v for v in values if v is not None]
    return sum(finite) / len(finite) if finite else None


def closed(episodes: list[dict], scenario: str) -> dict:
    here = [e for e in episodes if scenario == ALL or e["scenario"] == scenario]
    acc = [e for e in here if e["accident"]]
    normal = [e for e in here if not e["accident"]]

    def share(rows, *outcomes):
        return sum(e["outcome"] in outcomes for e in rows) / len(rows) if rows else None

    cleared = [e for e in here if e["time_to_clear_ratio"] is not None]
    own = sum(e["time_to_clear_s"] for e in cleared)
    expert = sum(e["expert_time_to_clear_s"] for e in cleared)
    return {
        "n": len(here),
        "collision": share(acc, "collision"),
        "timeout": share(acc, "timeout"),
        "failure": share(acc, "collision", "timeout"),
        "normal_failure": share(normal, "collision", "timeout"),
        "all_failure": share(here, "collision", "timeout"),
        "time_to_clear": own / expert if cleared and expert else None,
    }


def main() -> None:
    ap = harness.parser(__doc__)
    ap.add_argument("runs", type=Path)
    args = ap.parse_args()
    open_loop, episodes, order = collect(args.runs)
    held = [s for s in next(iter(open_loop.values())) if s != ALL]
    scenarios = [*sorted(held, key=schema.scenario_sort_key), ALL]
    out: dict = {"bench": "open_vs_closed", "runs": str(args.runs), "scenarios": {}}
    for scenario in scenarios:
        rows = {}
        for name in order:
            scores = {k: _mean(v) for k, v in open_loop[name][scenario].items()}
            rows[name] = {**scores, **closed(episodes.get(name, []), scenario)}
        print(f"\n## {scenario}\n")
        head = ["run", *OPEN, "accident collision", "accident timeout", "normal failure"]
        head += ["failure, all episodes", "time to clear ÷ expert's"]
        table = []
        for name, r in rows.items():
            cells = [r[k] for k in (*OPEN, "collision", "timeout", "normal_failure")]
            cells += [r["all_failure"], r["time_to_clear"]]
            table.append([name, *(format_figure(c) for c in cells)])
        harness.print_table(head, table)
        usable = [n for n in order if rows[n]["all_failure"] is not None]
        taus = {}
        for k in OPEN:
            ranked = [n for n in usable if rows[n][k] is not None]
            taus[k] = kendall(
                [rows[n][k] for n in ranked], [-rows[n]["all_failure"] for n in ranked]
            )
        print(
            "\nKendall τ against the failure rate over all episodes: "
            + ", ".join(f"{k} {format_figure(t)}" for k, t in taus.items())
        )
        out["scenarios"][scenario] = {"rows": rows, "kendall_tau": taus}
    harness.finish(out)


if __name__ == "__main__":
    sys.exit(main())
