"""`mmcd-model stress` outputs: `stress.json`, `stress.md`, one PNG per perturbation, and
`stress-timing.json` (wall time apart, so the same seed gives the same `stress.json` bytes)."""

from __future__ import annotations

import math
from pathlib import Path

from mmcd_data import schema
from mmcd_data.io.atomic import atomic_path, write_json, write_text
from mmcd_data.io.strict_json import to_plain
from mmcd_data.report import markdown as md
from mmcd_data.report.missing import MISSING, format_figure
from mmcd_model.evaluation.metrics import format_size

STRESS_JSON = "stress.json"
STRESS_MD = "stress.md"
TIMING_JSON = "stress-timing.json"
METRICS = (("adr", "ADR (recall of brake frames)"), ("ir", "IR (accuracy)"))


def write(out: Path, result: dict, timing: dict) -> list[Path]:
    write_json(out / STRESS_JSON, to_plain(result))
    write_text(out / STRESS_MD, markdown(result))
    write_json(out / TIMING_JSON, timing)
    return [
        out / STRESS_JSON,
        out / STRESS_MD,
        *(plot(out, name, p) for name, p in result["perturbations"].items()),
    ]


def _every(stride: int) -> str:
    return "every frame" if stride == 1 else f"one frame in {stride}"


def _cell(v) -> str:
    return format_figure(v)


def _strength(v) -> str:
    return v if isinstance(v, str) else f"{v:g}"


def _ps(cell: dict) -> str:
    n = cell.get("ps_bytes_total")
    return f"{format_size(n)} ({n} B)" if n else MISSING


def _link_table(p: dict) -> list[str]:
    """What each channel does to each row's message (perturb.Link)."""
    head = [
        "channel",
        "row",
        "message",
        "packets",
        "message lost",
        "airtime",
        "collaborators per frame",
    ]
    rows = [
        [
            point["strength"],
            role,
            f"{c['link']['message_bytes']} B",
            c["link"]["packets"],
            f"{c['link']['message_loss']:.1%}",
            f"{c['link']['airtime_ms']:.2f} ms",
            c["link"]["collaborators_per_frame"],
        ]
        for point in p["points"]
        for role, c in point["models"].items()
    ]
    return [*md.table(head, rows), ""]


def scenarios_of(result: dict) -> list[str]:
    names = {
        s
        for p in result["perturbations"].values()
        for pt in p["points"]
        for c in pt["models"].values()
        for s in c["scenarios"]
    }
    return sorted(names, key=schema.scenario_sort_key)


def markdown(result: dict, level: int = 1) -> str:
    h = "#" * level
    models = ", ".join(
        f"`{role}` = {m['checkpoint']} ({'+'.join(m['modalities'])}, trained on {m['trained_on']})"
        for role, m in result["models"].items()
    )
    cfg = result["config"]
    lines = [
        f"{h} Stress: {result['data']} (case {result['case']})",
        "",
        f"Models: {models}."
        + (f" `switching` = {result['switching']}." if result["switching"] else ""),
        f"{result['n_frames']} frames ({result['n_brake_frames']} brake), "
        f"{_every(cfg['frame_stride'])} of each "
        f"trial; seed {cfg['seed']}. ADR = recall of brake frames, IR = accuracy, "
        "PS = bytes of one "
        "collaborator's message as sent.",
        "",
    ]
    scenarios = scenarios_of(result)
    for name, p in result["perturbations"].items():
        head = [
            p["parameter"],
            "row",
            "PS",
            "all ADR",
            "all IR",
            *[f"{s} {m}" for s in scenarios for m in ("ADR", "IR")],
        ]
        rows = []
        for point in p["points"]:
            for role, c in point["models"].items():
                row = [
                    _strength(point["strength"]),
                    role,
                    _ps(c),
                    _cell(c["overall"]["adr"]),
                    _cell(c["overall"]["ir"]),
                ]
                for s in scenarios:
                    m = c["scenarios"].get(s, {})
                    row += [_cell(m.get("adr")), _cell(m.get("ir"))]
                rows.append(row)
        lines += [f"{h}# {name}", "", *md.table(head, rows), ""]
        if name == "link":
            lines += _link_table(p)
    for name, why in result["skipped"].items():
        lines.append(f"`{name}` left out: {why}.")
    return "\n".join(lines).rstrip() + "\n"


def plot(out: Path, name: str, p: dict) -> Path:
    """ADR and IR against strength, one line per row; categorical strengths at even spacing."""
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    strengths = [pt["strength"] for pt in p["points"]]
    categorical = any(isinstance(s, str) for s in strengths)
    xs = list(range(len(strengths))) if categorical else strengths
    roles = list(dict.fromkeys(r for pt in p["points"] for r in pt["models"]))
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), dpi=100)
    for ax, (key, title) in zip(axes, METRICS):
        for role in roles:
            ys = [pt["models"].get(role, {}).get("overall", {}).get(key) for pt in p["points"]]
            ax.plot(xs, [math.nan if y is None else y for y in ys], marker="o", label=role)
        ax.set_xlabel(p["parameter"])
        ax.set_ylabel(key.upper())
        ax.set_ylim(-0.03, 1.03)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        if categorical:
            ax.set_xticks(xs, [str(s) for s in strengths])
    axes[0].legend()
    fig.suptitle(name)
    fig.tight_layout()
    path = out / f"{name}.png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path
