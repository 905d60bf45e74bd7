"""`mmcd-model drive` outputs: `drive.json` (`drive.summary`), `drive.md` (its tables) and
`drive.png` (the rates per policy, and a few accident-prone episodes' traces against the
expert's), each written under a temporary name and renamed (`mmcd_data.io.atomic`)."""

from __future__ import annotations

import math
from pathlib import Path

from mmcd_data.io.atomic import atomic_path, write_json, write_text
from mmcd_data.io.strict_json import to_plain
from mmcd_data.report import markdown as md
from mmcd_data.report.missing import MISSING, format_figure, is_missing
from mmcd_model.evaluation.drive_stats import OUTCOMES, OVERALL, rate

DRIVE_JSON = "drive.json"
DRIVE_MD = "drive.md"
DRIVE_PNG = "drive.png"
GAP_SHOWN_M = 40.0  # the traces' distance axis
TRACED = 3  # accident-prone trials whose traces the figure shows: the first of each scenario
SECTIONS = (
    ("accident", "Accident-prone episodes"),
    ("normal", "Normal episodes"),
    ("all", "All episodes"),
)


def write(out: Path, result: dict, traces: list[dict]) -> list[Path]:
    write_json(out / DRIVE_JSON, to_plain(result))
    write_text(out / DRIVE_MD, markdown(result))
    figure(out / DRIVE_PNG, result, traces)
    return [out / DRIVE_JSON, out / DRIVE_MD, out / DRIVE_PNG]


# --- tables ------------------------------------------------------------------------------------
def _rate(r: dict) -> str:
    if is_missing(r["rate"]):
        return MISSING
    return f"{r['rate']:.2f} [{r['low']:.2f}, {r['high']:.2f}]"


def _spread(s: dict, spec: str) -> str:
    if not s["n"]:
        return MISSING
    return f"{format(s['mean'], spec)} / {format(s['min'], spec)}"


def _settings(result: dict) -> list[str]:
    cfg = result["config"]
    lines = []
    if cfg["latency_frames"]:
        lines.append(
            f"Every policy's decision is applied {cfg['latency_frames']} frame(s) late "
            "(the ego drives, no brake, until the first arrives)."
        )
    if cfg["lidar_failure"] is not None:
        lines.append(
            f"Model policies: LiDAR failure of {cfg['lidar_failure']}"
            + (f" from {cfg['lidar_failure_from_s']:g} s" if cfg["lidar_failure_from_s"] else "")
            + (
                f" with probability {cfg['lidar_failure_probability']:g}"
                if cfg["lidar_failure_probability"] is not None
                else ""
            )
            + "."
        )
    if cfg["fallback"]:
        lines.append(f"Model policies fall back to `{cfg['fallback']}`.")
    return lines


def markdown(result: dict) -> str:
    cfg = result["config"]
    policies = ", ".join(
        f"`{p['label']}`" + (f" ({p['ckpt']})" if p["ckpt"] and p["ckpt"] != p["label"] else "")
        for p in result["policies"]
    )
    episode = cfg["episode"]
    lines = [
        f"# Closed-loop drive (seed {result['seed']})",
        "",
        f"Policies: {policies}. Episodes: trials 0–{cfg['trials'] - 1} of "
        f"{', '.join(cfg['scenarios'])}, generated with seed {result['seed']} (the built-in "
        "training set is seed 0), the odd ones accident-prone. Each ends on a collision, on "
        f"clearing the conflict zone by {episode['clear_margin_m']:g} m, or at "
        f"{episode['limit_factor']:g} × the expert's time to clear that trial (capped at "
        f"{episode['expert_cap_s']:g} s). Rates: the share of n, with its Wilson 95 % interval; "
        "time to clear: the policy's over the expert's, on the episodes both cleared; min gap "
        "and min TTC to the hazard: mean / least over the episodes.",
        *(["", *_settings(result)] if _settings(result) else []),
        "",
    ]
    scenarios = [s for s in next(iter(result["aggregates"].values()), {}) if s != OVERALL]
    rows = [(f"`{label}`", by) for label, by in result["aggregates"].items()]
    lines += [
        "## Summary",
        "",
        "Success / collision / timeout counts: per scenario of its accident-prone episodes, then "
        "of all accident-prone and all normal ones.",
        "",
        *summary_table(rows, scenarios),
        "",
    ]
    for kind, title in SECTIONS:
        hazard = kind == "accident"
        head = ["policy", "scenario", "n", *OUTCOMES, "time to clear ÷ expert's"]
        head += ["min gap m", "min TTC s"] if hazard else []
        head += ["brake share"]
        body = []
        for label, by_scenario in result["aggregates"].items():
            for scenario, kinds in by_scenario.items():
                g = kinds[kind]
                row = [f"`{label}`", "**all**" if scenario == OVERALL else scenario, str(g["n"])]
                row += [_rate(g[o]) for o in OUTCOMES]
                row.append(format_figure(g["time_to_clear"]["ratio"], ".2f"))
                if hazard:
                    row += [_spread(g["min_gap_m"], ".2f"), _spread(g["min_ttc_s"], ".2f")]
                row.append(format_figure(g["brake_share"], ".2f"))
                body.append(row)
        lines += [f"## {title}", "", *md.table(head, body), ""]
    return "\n".join(lines).rstrip() + "\n"


def outcome_counts(g: dict) -> str:
    """A group's episodes as `success/collision/timeout` counts (of its n)."""
    return "/".join(str(g[o]["k"]) for o in OUTCOMES)


def failure_rate(g: dict) -> dict:
    """The share of a group's episodes that did not succeed (a collision or a timeout), as
    `drive_stats.rate`: the closed-loop figure to rank policies by, since a policy that never
    goes never collides (its collision rate alone would flatter it)."""
    return rate(g["collision"]["k"] + g["timeout"]["k"], g["n"])


def summary_table(
    rows: list[tuple[str, dict]], scenarios: list[str], spread: dict[str, str] | None = None
) -> list[str]:
    """One line per policy (its name, its `aggregates` entry): per scenario the success /
    collision / timeout counts of its accident-prone episodes, then of all accident-prone and
    all normal ones, the accident-prone collision rate and the failure rate over all episodes
    (`failure_rate`), each with its Wilson interval, and the time to clear over the expert's;
    with `spread`, a last column of it per name (the failure rate over seeds, say)."""
    head = [
        "policy",
        *scenarios,
        "accident-prone",
        "normal",
        "collision rate, accident-prone",
        "failure rate, all",
        "time to clear ÷ expert's",
        *(["failure rate over seeds"] if spread is not None else []),
    ]
    body = []
    for name, by_scenario in rows:
        every = by_scenario[OVERALL]
        row = [name, *(outcome_counts(by_scenario[s]["accident"]) for s in scenarios)]
        row += [outcome_counts(every["accident"]), outcome_counts(every["normal"])]
        row += [_rate(every["accident"]["collision"]), _rate(failure_rate(every["all"]))]
        row.append(format_figure(every["all"]["time_to_clear"]["ratio"], ".2f"))
        if spread is not None:
            row.append(spread.get(name, MISSING))
        body.append(row)
    return md.table(head, body)


# --- figure ------------------------------------------------------------------------------------
def traces_of(policies, results) -> list[dict]:
    """The traces the figure shows: for the first accident-prone trial of each scenario (up to
    TRACED), the expert's and every policy's (`drive.TrialResult`s, in the run's order)."""
    shown, seen = [], set()
    for r in results:
        if not r.spec.accident or r.spec.scenario in seen or len(shown) == TRACED:
            continue
        seen.add(r.spec.scenario)
        shown.append(
            {
                "trial": f"{r.spec.scenario} {r.spec.index}",
                "expert": r.expert.trace,
                "policies": {p.label: e.trace for p, e in zip(policies, r.episodes, strict=True)},
            }
        )
    return shown


def figure(path: Path, result: dict, traces: list[dict]) -> Path:
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    rows = 1 + len(traces)
    fig, axes = plt.subplots(rows, 3, figsize=(13, 3.2 * rows), dpi=100, squeeze=False)
    labels = list(result["aggregates"])
    for ax, (kind, title) in zip(axes[0], SECTIONS):
        _rates(ax, result, labels, kind, title)
    handles, names = axes[0][0].get_legend_handles_labels()
    # above the panels: a policy's label can be a checkpoint's whole path
    fig.legend(handles, names, loc="upper center", ncol=min(len(labels), 3), fontsize=8)
    colours = {label: f"C{i}" for i, label in enumerate(labels)}
    for row, shown in zip(axes[1:], traces):
        _traces(row, shown, colours)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / (3.2 * rows)))  # room for the legend
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


def _rates(ax, result: dict, labels: list[str], kind: str, title: str) -> None:
    """Success, collision and timeout rates of each policy over all scenarios, with their
    Wilson intervals as error bars."""
    width = 0.8 / max(len(labels), 1)
    for i, label in enumerate(labels):
        g = result["aggregates"][label][OVERALL][kind]
        xs = [k + (i - (len(labels) - 1) / 2) * width for k in range(len(OUTCOMES))]
        ys = [math.nan if g[o]["rate"] is None else g[o]["rate"] for o in OUTCOMES]
        err = [
            [0 if g[o]["rate"] is None else g[o]["rate"] - g[o]["low"] for o in OUTCOMES],
            [0 if g[o]["rate"] is None else g[o]["high"] - g[o]["rate"] for o in OUTCOMES],
        ]
        ax.bar(xs, ys, width, yerr=err, capsize=3, label=label, color=f"C{i}")
    n = result["aggregates"][labels[0]][OVERALL][kind]["n"] if labels else 0
    ax.set_xticks(range(len(OUTCOMES)), OUTCOMES)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("share of episodes")
    ax.set_title(f"{title} (n = {n} each)", fontsize=10)
    ax.grid(axis="y", alpha=0.3)


def _traces(row, shown: dict, colours: dict[str, str]) -> None:
    """Speed, brake and distance to the hazard against time: each policy, and the expert."""
    lines = [("expert (reference)", shown["expert"], "k", "--")]
    lines += [(label, t, colours[label], "-") for label, t in shown["policies"].items()]
    for i, (name, trace, colour, style) in enumerate(lines):
        row[0].plot(trace.t_s, trace.speed, style, color=colour, label=name, lw=1.2)
        # brake[k] is the decision on frame k, for the period after it: a step from t_s[k];
        # each line a little apart, so policies that brake alike do not hide each other
        lifted = [b + 0.03 * i for b in trace.brake]
        row[1].step(trace.t_s[: len(lifted)], lifted, style, color=colour, where="post")
        if trace.hazard_gap_m is not None:
            row[2].plot(trace.t_s, trace.hazard_gap_m, style, color=colour, lw=1.2)
    for ax, ylabel in zip(row, ("speed m/s", "brake", "gap to hazard m")):
        ax.set_xlabel("t s")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.set_title(shown["trial"], fontsize=10)
    row[1].set_yticks([0, 1], ["drive", "brake"])
    row[2].set_ylim(0, GAP_SHOWN_M)  # the approach is what matters, not the start far away
    row[0].legend(fontsize=7)
