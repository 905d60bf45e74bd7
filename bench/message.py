"""The message's Pareto front: the Case C teacher trained at several message sizes, ADR and IR
against the bytes one collaborator sends (docs/model.md §2, "The collaborator message").

    python bench/message.py --data DATASET --out runs/message [--points all] [--seed 0]
        [--validation] [--results runs/paper/ground/results.json] [--figure docs/figures/X.png]

Each point is the cpu preset with the message switches of `POINTS` (`mmcd_model.nets.message`),
fitted by `mmcd-model fit`'s own code and scored by `mmcd-model eval`'s. `--validation` is the
choice: each fit holds out the pinned 2 validation trials per scenario of the built-in set's
seed 0 (manifests/splits/builtin-seed0-val.json) and is scored on them, with the test split
unread; without it, the report: each fit trains on all 12 train trials per scenario as the cpu
preset's teacher does and is scored on the test split. A point whose fit is in --out is scored
again, not refitted. `--results` adds the STG and COOPERNAUT (Case B) rows of a `reproduce`
run to the table and figure; the paper's points (Table II, its PS in KB, the mean of its three
scenarios) are always drawn. Writes message.json, message.md and the figure; ends with one
JSON line.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import harness  # a sibling in bench/

from mmcd_data import schema
from mmcd_data.io.atomic import write_json, write_text
from mmcd_data.report import markdown as md
from mmcd_data.report.missing import format_figure
from mmcd_model.evaluation import evaluate
from mmcd_model.evaluation.paper_results import PAPER_PS_KB, paper_value
from mmcd_model.nets import checkpoint as ck
from mmcd_model.nets.message import layout_of
from mmcd_model.training import train

# Every point sets every message switch, so a point is the same whatever the preset's own
# message lines say: the paper's message (ModelConfig's defaults) with the point's changes.
PAPERS = {
    "message_tokens": 0,
    "message_lidar_dim": 0,
    "message_rgb_dim": 0,
    "message_token_choice": "score",
    "message_squeeze": "linear",
    "message_codec": "float32",
    "message_pose": "float32",
    "message_budget": 0,
}
COMPACT = {"message_codec": "int8", "message_pose": "float16"}
INT4 = COMPACT | {"message_codec": "int4"}
POINTS = {  # name → the [model] message switches over the cpu preset
    "float32": {},
    "int8": {"message_codec": "int8"},
    # int4 with nothing narrowed (1280 B): whether the codec in the loop alone costs the teacher
    "int4": INT4,
    "int4-32x32-rgb64": INT4
    | {
        "message_tokens": 32,
        "message_lidar_dim": 32,
        "message_rgb_dim": 64,
    },
    "int8-32x16-rgb128": COMPACT
    | {"message_tokens": 32, "message_lidar_dim": 16, "message_rgb_dim": 128},
    "int8-16x16-rgb64": COMPACT
    | {"message_tokens": 16, "message_lidar_dim": 16, "message_rgb_dim": 64},
    "int8-16x8-rgb32": COMPACT
    | {"message_tokens": 16, "message_lidar_dim": 8, "message_rgb_dim": 32},
    "int4-24x16-rgb64": INT4
    | {
        "message_tokens": 24,
        "message_lidar_dim": 16,
        "message_rgb_dim": 64,
    },
    "int4-16x16-rgb64": INT4
    | {
        "message_tokens": 16,
        "message_lidar_dim": 16,
        "message_rgb_dim": 64,
    },
    # wider LiDAR parts within 400 B: post-training int4 of the float32 model costs nothing, so
    # the narrowing (keypoints, feature values), not the codec, is what the ADR pays for
    "int4-16x32-rgb64": INT4
    | {
        "message_tokens": 16,
        "message_lidar_dim": 32,
        "message_rgb_dim": 64,
    },
    "int4-24x20-rgb64": INT4
    | {
        "message_tokens": 24,
        "message_lidar_dim": 20,
        "message_rgb_dim": 64,
    },
    # the RGB feature whole at int4 (336 B): whether the RGB narrowing is part of the loss
    "int4-16x16-rgb256": INT4 | {"message_tokens": 16, "message_lidar_dim": 16},
    # the 240 B message (the cpu preset's before) with its narrowing maps started as a
    # projection, and with a residual MLP on the sender before it (message.Squeeze)
    "int4-16x16-rgb64-projection": INT4
    | {
        "message_tokens": 16,
        "message_lidar_dim": 16,
        "message_rgb_dim": 64,
        "message_squeeze": "projection",
    },
    "int4-16x16-rgb64-mlp": INT4
    | {
        "message_tokens": 16,
        "message_lidar_dim": 16,
        "message_rgb_dim": 64,
        "message_squeeze": "mlp",
    },
    # every keypoint at 12 values (352 B): all of the encoder's 32 places, fewer values each
    "int4-32x12-rgb64-projection": INT4
    | {
        "message_lidar_dim": 12,
        "message_rgb_dim": 64,
        "message_squeeze": "projection",
    },
    # the 16 farthest keypoints, each pooling its neighbours (message.TokenPool), not the top 16
    "int4-16x16-rgb64-pool": INT4
    | {
        "message_tokens": 16,
        "message_lidar_dim": 16,
        "message_rgb_dim": 64,
        "message_token_choice": "pool",
        "message_squeeze": "projection",
    },
}
VALIDATION_PIN = Path(__file__).resolve().parents[1] / "manifests/splits/builtin-seed0-val.json"
REFERENCE_RUNS = {"STG": "STG", "B": "COOPERNAUT (Case B)"}


def fit_and_score(data: Path, out: Path, name: str, seed: int, validation: bool) -> dict:
    run = out / name
    if not (run / "best.pt").exists():
        options = {"val_trials": 2, "val_pin": str(VALIDATION_PIN)} if validation else {}
        sets = tuple(f"model.{k}={json.dumps(v)}" for k, v in (PAPERS | POINTS[name]).items())
        cfg = train.fit_config(
            str(data / "cases" / "C"), str(run), "cpu", preset_set=sets, seed=seed, **options
        )
        train.run(cfg)
    if validation:  # the epoch best.pt holds: the first with the highest validation score
        with open(run / "log.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        best = max(rows, key=lambda r: float(r["val_score"]))
        return {
            "adr": float(best["val_adr"]),
            "ir": float(best["val_ir"]),
            "val_score": float(best["val_score"]),
            "epoch": int(best["epoch"]),
            "ps_bytes_total": _ps(run),
        }
    result = evaluate.run(
        evaluate.EvalConfig(ckpt=str(run / "best.pt"), data=str(data / "cases" / "C" / "test"))
    )
    return {
        "adr": result["overall"]["adr"],
        "ir": result["overall"]["ir"],
        "ps_bytes": result["ps_bytes"],
        "ps_bytes_total": result["ps_bytes_total"],
        "scenarios": {k: (v["adr"], v["ir"]) for k, v in result["scenarios"].items()},
    }


def _ps(run: Path) -> int:
    _, ckpt = ck.load_checkpoint(run / "best.pt")
    return layout_of(ck.model_config_of(ckpt, run / "best.pt")).bytes


def paper_points() -> dict:
    """The paper's Table II: PS (KB = 1024 B) and the mean ADR / IR of its three scenarios."""
    out = {}
    for run, label in (("C", "MMCD"), ("B", "COOPERNAUT"), ("STG", "STG"), ("D", "Case D")):
        values = {
            m: [paper_value(run, sc, m) for sc in schema.GROUND_SCENARIOS] for m in ("adr", "ir")
        }
        if all(v is not None for vs in values.values() for v in vs):
            out[f"paper {label}"] = {
                "ps_bytes_total": round(PAPER_PS_KB[run] * 1024),
                **{m: sum(vs) / len(vs) for m, vs in values.items()},
            }
    return out


def reference_points(results: Path | None) -> dict:
    if results is None:
        return {}
    runs = json.loads(results.read_text())["runs"]
    return {
        label: {
            "adr": runs[name]["overall"]["adr"],
            "ir": runs[name]["overall"]["ir"],
            "ps_bytes_total": runs[name]["ps_bytes_total"],
        }
        for name, label in REFERENCE_RUNS.items()
        if name in runs and "overall" in runs[name]
    }


def markdown(points: dict, references: dict, paper: dict, scored_on: str) -> str:
    head = ["point", "bytes per collaborator", "ADR", "IR"]
    ours = sorted(points.items(), key=lambda kv: -kv[1]["ps_bytes_total"])
    rows = [
        [name, p["ps_bytes_total"], format_figure(p["adr"]), format_figure(p["ir"])]
        for name, p in [*ours, *{**references, **paper}.items()]
    ]
    return "\n".join([f"Scored on {scored_on}.", "", *md.table(head, rows)]) + "\n"


def figure(path: Path, points: dict, references: dict, paper: dict, scored_on: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharex=True)
    ours = sorted(points.items(), key=lambda kv: kv[1]["ps_bytes_total"])
    for ax, metric in zip(axes, ("adr", "ir")):
        xs = [p["ps_bytes_total"] for _, p in ours]
        ax.plot(xs, [p[metric] for _, p in ours], "o-", label="MMCD teacher (ours)")
        for name, p in ours:
            ax.annotate(name, (p["ps_bytes_total"], p[metric]), fontsize=6, rotation=20)
        for marker, group in (("s", references), ("^", paper)):
            for name, p in group.items():
                ax.plot(p["ps_bytes_total"], p[metric], marker, label=name)
        ax.set_xscale("log")
        ax.set_xlabel("bytes one collaborator sends per frame")
        ax.set_ylabel(metric.upper())
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"Message size against the teacher's decisions ({scored_on})")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    ap = harness.parser(__doc__, out="the fits, message.json, message.md and the figure")
    ap.add_argument("--data", type=Path, required=True, help="dataset holding cases/C")
    ap.add_argument("--points", nargs="+", default=["all"], choices=["all", *POINTS])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--validation", action="store_true", help="score the choice on validation")
    ap.add_argument("--results", type=Path, help="a reproduce results.json with STG and B rows")
    ap.add_argument("--figure", type=Path, help="default: OUT/message.png")
    args = ap.parse_args()
    names = list(POINTS) if "all" in args.points else args.points
    points = {n: fit_and_score(args.data, args.out, n, args.seed, args.validation) for n in names}
    scored_on = (
        "the 2 pinned validation trials per scenario (the choice)"
        if args.validation
        else f"the test split, seed {args.seed}"
    )
    references, paper = reference_points(args.results), paper_points()
    write_json(args.out / "message.json", {"scored_on": scored_on, "points": points})
    write_text(args.out / "message.md", markdown(points, references, paper, scored_on))
    figure(args.figure or args.out / "message.png", points, references, paper, scored_on)
    print(markdown(points, references, paper, scored_on))
    harness.finish({n: [p["ps_bytes_total"], p["adr"], p["ir"]] for n, p in points.items()})


if __name__ == "__main__":
    main()
