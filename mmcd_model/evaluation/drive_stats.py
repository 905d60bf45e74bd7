"""`mmcd-model drive`'s aggregates: per policy, per scenario and over all of them (`all`), the
accident-prone and normal episodes apart (and together), from the episodes' summaries.

Per group:
- `success`, `collision`, `timeout`: k of n episodes, the rate and its Wilson 95 % interval
  (`mmcd_data.report.metrics.wilson_interval`): with a few dozen episodes a rate is uncertain by
  tens of points, and the interval says by how much;
- `time_to_clear`: over the episodes the policy and the expert both cleared, the mean time of
  each and their ratio (the policy's total over the expert's: 1 is as fast, 1.3 took 30 % longer);
- `min_gap_m`, `min_ttc_s`: over episodes with a hazard (the accident-prone ones), the mean and
  the least of each episode's least footprint distance and least time to collision to it; an
  episode never on a course to meet the hazard has no TTC and is not counted there;
- `brake_share`: the mean share of frames braked.

A figure with nothing to take it over (no episode, no episode cleared) is None, which
`strict_json` writes as null and the tables as `–`.
"""

from __future__ import annotations

import math

from mmcd_data import schema
from mmcd_data.report.metrics import wilson_interval

OUTCOMES = ("success", "collision", "timeout")  # mmcd_data.sim.episode's outcomes, in this order
KINDS = ("accident", "normal", "all")  # accident-prone episodes, normal ones, both
OVERALL = "all"  # the row over every scenario


def rate(k: int, n: int) -> dict:
    low, high = wilson_interval(k, n)
    return {
        "k": k,
        "n": n,
        "rate": k / n if n else None,
        "low": None if math.isnan(low) else low,
        "high": None if math.isnan(high) else high,
    }


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def _spread(values: list[float]) -> dict:
    return {"n": len(values), "mean": _mean(values), "min": min(values) if values else None}


def group(rows: list[dict]) -> dict:
    """The figures of one group of episode summaries (`drive.episode_row`)."""
    n = len(rows)
    cleared = [
        (r["time_to_clear_s"], r["expert_time_to_clear_s"])
        for r in rows
        if r["time_to_clear_s"] is not None and r["expert_time_to_clear_s"] is not None
    ]
    own, expert = [c[0] for c in cleared], [c[1] for c in cleared]
    hazard = [r for r in rows if r["hazard"] is not None]
    return {
        "n": n,
        **{o: rate(sum(r["outcome"] == o for r in rows), n) for o in OUTCOMES},
        "time_to_clear": {
            "n": len(cleared),
            "mean_s": _mean(own),
            "expert_mean_s": _mean(expert),
            "ratio": sum(own) / sum(expert) if cleared and sum(expert) > 0 else None,
        },
        "min_gap_m": _spread([r["min_gap_m"] for r in hazard if r["min_gap_m"] is not None]),
        "min_ttc_s": _spread([r["min_ttc_s"] for r in hazard if r["min_ttc_s"] is not None]),
        "brake_share": _mean([r["brake_share"] for r in rows]),
    }


def aggregate(rows: list[dict], labels: list[str]) -> dict:
    """{policy: {scenario or "all": {"accident" | "normal" | "all": group}}}, the scenarios in
    the project's order (`schema.scenario_sort_key`)."""
    scenarios = sorted({r["scenario"] for r in rows}, key=schema.scenario_sort_key)
    out: dict = {}
    for label in labels:
        mine = [r for r in rows if r["policy"] == label]
        out[label] = {}
        for scenario in [*scenarios, OVERALL]:
            here = [r for r in mine if scenario == OVERALL or r["scenario"] == scenario]
            out[label][scenario] = {
                "accident": group([r for r in here if r["accident"]]),
                "normal": group([r for r in here if not r["accident"]]),
                "all": group(here),
            }
    return out
