"""The dataset card `README.md` (docs/data-contract.md §3.5): Hugging Face YAML front matter and the
sections Structure, Fields, Splits, Creation, Limitations, every figure computed from the manifest
rows.

General on purpose: ingest writes the root card, split writes one per case folder. `splits`
maps a split name to shard path globs relative to the card's folder; rows fall in a split by
their `shard` column. `creation` is rendered as given (settings that made the data), except
`hazard_visibility`, a per-scenario table of the ground-truth visibility counts where the source
has them, and `license`.
"""

from __future__ import annotations

import fnmatch
import os
from collections import Counter, defaultdict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from mmcd_data import schema
from mmcd_data.dataset.samples import hazard_box
from mmcd_data.io.atomic import write_text
from mmcd_data.report import markdown as md
from mmcd_data.report.missing import MISSING
from mmcd_data.trial import Trial

DEFAULT_LICENSE = "apache-2.0"
UNSPLIT = "full"  # the root dataset is not split; `mmcd-data split` writes train/test case folders


# The per-scenario counts of frames carrying the auxiliary targets' ground truth (the card's
# "Ground truth" table)
GROUND_TRUTH_COUNTS = ("frames", "hazard_box_frames", "actors_frames")
# The per-scenario counts of trials carrying the optional streams (the card's "Optional streams"
# table): a trial has depth where a frame has a depth image, boxes where a frame has actors.
OPTIONAL_COUNTS = ("trials", "depth_trials", "actors_trials")


def hazard_counts(trial: Trial) -> dict[str, int]:
    """Over brake frames with ground-truth visibility: how often the ego sees the hazard actor not
    at all, and how often a collaborator in range has more LiDAR returns on it than the ego; and
    over all frames, how many carry the ground truth the auxiliary targets come from (the
    hazard's box, every vehicle's boxes: docs/data-contract.md §3.3)."""
    out = {"brake_frames": 0, "ego_blind": 0, "collab_sees_more": 0}
    out |= {"frames": len(trial.frames)} | dict.fromkeys(GROUND_TRUTH_COUNTS[1:], 0)
    out |= {
        "trials": 1,
        "depth_trials": int(
            any(obs.depth_mm is not None for f in trial.frames for obs in f.agents.values())
        ),
        "actors_trials": int(any((f.actors or {}).get("actors") is not None for f in trial.frames)),
    }
    for f in trial.frames:
        out["actors_frames"] += int((f.actors or {}).get("actors") is not None)
        out["hazard_box_frames"] += int(hazard_box(f.actors) is not None)
        seen = (f.hazard or {}).get("agents") or {}
        if not f.action["brake"] or schema.EGO not in seen:
            continue
        ego = seen[schema.EGO]
        out["brake_frames"] += 1
        out["ego_blind"] += int(not ego.get("lidar_returns") and not ego.get("pixels"))
        out["collab_sees_more"] += int(
            any(
                seen[a].get("lidar_returns", 0) > ego.get("lidar_returns", 0)
                for a in f.agents
                if a != schema.EGO and a in seen
            )
        )
    return out


def notes_summary(entries: list[Mapping[str, Any]]) -> dict[str, str]:
    """Card lines for what kept trials lack or had repaired (quarantine entries of severity
    `note`): "ego rgb absent" → "in 2 trials". Nothing when there is nothing to say."""
    absent: dict[str, set[str]] = defaultdict(set)
    noted: dict[str, set[str]] = defaultdict(set)
    for e in entries:
        if e.get("severity") != "note":
            continue
        if e.get("absent"):
            agent, _, modality = e["absent"].partition(".")
            absent[f"{agent} {modality} absent"].add(e.get("trial_id", e["path"]))
        elif e.get("note"):  # e.g. quaternions_normalised → "quaternions normalised"
            noted[e["note"].replace("_", " ")].add(e.get("trial_id", e["path"]))
    lines = {k: f"in {len(v)} trial(s)" for k, v in sorted(absent.items()) + sorted(noted.items())}
    notes = sum(e.get("severity") == "note" for e in entries)
    return {"notes on kept trials (this run)": notes, **lines} if notes else {}


def optional_streams(
    hazard: Mapping[str, Mapping[str, int]], entries: list[Mapping[str, Any]]
) -> dict[str, Any]:
    """The card's "Optional streams" table, per scenario the trials with depth and with
    ground-truth boxes (`hazard`: the merged `hazard_counts`), where there is something to say:
    some trial has depth or lacks boxes, or an optional stream was left out, ignored or
    registered (a note in `entries`). Nothing otherwise, so a card of generated trials without
    depth reads as before."""
    counts = {sc: {k: h.get(k, 0) for k in OPTIONAL_COUNTS} for sc, h in sorted(hazard.items())}
    noted = any(
        e.get("severity") == "note" and str(e.get("note", "")).endswith(schema.OPTIONAL_NOTE_TAILS)
        for e in entries
    )
    mixed = any(c["depth_trials"] or c["actors_trials"] < c["trials"] for c in counts.values())
    return {"optional_streams": counts} if noted or mixed else {}


def merge_hazard(total: dict[str, int], counts: Mapping[str, int]) -> None:
    for k, v in counts.items():
        total[k] = total.get(k, 0) + v


def split_rows(rows: list[Mapping], splits: Mapping[str, list[str]]) -> dict[str, list[Mapping]]:
    return {
        name: [r for r in rows if any(fnmatch.fnmatch(r["shard"], p) for p in patterns)]
        for name, patterns in splits.items()
    }


def scenario_stats(rows: list[Mapping]) -> dict[str, Any]:
    trials = {r["trial_id"] for r in rows}
    braking_trials = {r["trial_id"] for r in rows if r["brake"]}
    agents = [len(r["agents"]) for r in rows]
    return {
        "trials": len(trials),
        "trials_with_braking": len(braking_trials),
        "frames": len(rows),
        "brake_frames": sum(int(r["brake"]) for r in rows),
        "brake_share": sum(int(r["brake"]) for r in rows) / len(rows) if rows else 0.0,
        "agents_mean": sum(agents) / len(agents) if agents else 0.0,
        "agents_hist": dict(sorted(Counter(agents).items())),
        "bytes": sum(sum(r["sizes"].values()) for r in rows),
    }


def by_scenario(rows: list[Mapping]) -> dict[str, list[Mapping]]:
    out: dict[str, list[Mapping]] = defaultdict(list)
    for r in rows:
        out[r["scenario"]].append(r)
    return dict(sorted(out.items()))


def member_bytes(rows: list[Mapping]) -> dict[str, int]:
    """Bytes per member kind: `rgb.jpg`, `lidar.npy`, `depth.npy` (where recorded), `meta.json`,
    `brake.cls`."""
    out: Counter = Counter()
    for r in rows:
        for name, size in r["sizes"].items():
            out[schema.parse_member(name)[1]] += size
    return dict(sorted(out.items()))


def shard_bytes(folder: Path, rows: list[Mapping]) -> int:
    shards = {r["shard"] for r in rows}
    return sum(os.path.getsize(folder / s) for s in shards if (folder / s).exists())


def features(rows: list[Mapping]) -> list[dict[str, Any]]:
    """One feature per member name seen, typed as the Hugging Face WebDataset loader decodes
    them."""
    names = sorted(
        {n for r in rows for n in r["sizes"]},
        key=lambda n: (
            schema.parse_member(n)[0] is None,
            schema.agent_sort_key(schema.parse_member(n)[0] or schema.EGO),
            n,
        ),
    )
    out = []
    for n in names:
        if n.endswith(schema.RGB_SUFFIX):
            out.append({"name": n, "dtype": "image"})
        elif n.endswith(schema.LIDAR_SUFFIX):
            out.append({"name": n, "sequence": {"sequence": "float32"}})
        elif n.endswith((schema.DEPTH_SUFFIX, schema.TARGET_DEPTH_SUFFIX)):  # (H, W) uint16 mm
            out.append({"name": n, "sequence": {"sequence": "uint16"}})
        elif n == schema.MEMBER_TARGET_OCCUPANCY:
            out.append({"name": n, "sequence": {"sequence": {"sequence": "uint8"}}})
        elif n == schema.MEMBER_BRAKE:
            out.append({"name": n, "dtype": "int64"})
        elif n == schema.MEMBER_META:
            out.append(
                {
                    "name": n,
                    "struct": [
                        {"name": "scenario", "dtype": "string"},
                        {"name": "trial_id", "dtype": "string"},
                        {"name": "frame", "dtype": "int64"},
                        {"name": "t_ns", "dtype": "int64"},
                        {"name": "brake", "dtype": "int64"},
                        {"name": "brake_raw", "dtype": "float64"},
                    ],
                }
            )
    return out


def front_matter(
    title: str,
    rows: list[Mapping],
    parts: dict[str, list[Mapping]],
    splits: Mapping[str, list[str]],
    license_id: str,
) -> str:
    configs = [
        {
            "config_name": "default",
            "default": True,
            "data_files": [
                {"split": name, "path": list(patterns)} for name, patterns in splits.items()
            ],
        }
    ]
    meta = {
        "pretty_name": title,
        "license": license_id,
        "task_categories": ["robotics", "image-classification"],
        "tags": [
            "autonomous-driving",
            "connected-autonomy",
            "collaborative-perception",
            "lidar",
            "webdataset",
        ],
        "size_categories": [size_category(len(rows))],
        "configs": configs,
        "dataset_info": {
            "features": features(rows),
            "splits": [
                {
                    "name": name,
                    "num_bytes": scenario_stats(part)["bytes"],
                    "num_examples": len(part),
                }
                for name, part in parts.items()
            ],
        },
    }
    return "---\n" + yaml.safe_dump(meta, sort_keys=False, allow_unicode=True, width=120) + "---\n"


def size_category(n: int) -> str:
    for limit, label in (
        (1_000, "n<1K"),
        (10_000, "1K<n<10K"),
        (100_000, "10K<n<100K"),
        (1_000_000, "100K<n<1M"),
    ):
        if n < limit:
            return label
    return "1M<n<10M"


def stats_table(rows: list[Mapping]) -> str:
    lines = []
    for scenario, part in [*by_scenario(rows).items(), ("**all**", rows)]:
        s = scenario_stats(part)
        hist = ", ".join(f"{k}: {v}" for k, v in s["agents_hist"].items())
        lines.append(
            [
                scenario,
                s["trials"],
                s["trials_with_braking"],
                s["frames"],
                s["brake_frames"],
                f"{100 * s['brake_share']:.1f} %",
                f"{s['agents_mean']:.2f}",
                hist,
                human(s["bytes"]),
            ]
        )
    return md.text(
        [
            "scenario",
            "trials",
            "trials with braking",
            "frames",
            "brake frames",
            "brake share",
            "agents / frame",
            "agents per frame (count: frames)",
            "bytes",
        ],
        lines,
    )


def human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"


def structure_section(folder: Path, rows: list[Mapping], splits: Mapping[str, list[str]]) -> str:
    shards = sorted({r["shard"] for r in rows})
    kinds = member_bytes(rows)
    lines = [
        "## Structure",
        "",
        "WebDataset tar shards, one sample per ego frame, key `{trial_id}_{frame:06d}`; "
        "`manifest.parquet` has one row per sample (key, trial_id, scenario, frame, t_ns, brake, "
        "agents, modalities, shard, offset, sizes, sha256). Shards are byte-reproducible: fixed "
        "mtime, uid/gid 0, sorted members, ustar format.",
        "",
        f"- shards: {len(shards)} "
        f"({', '.join('`' + p + '`' for ps in splits.values() for p in ps)}), "
        f"{human(shard_bytes(folder, rows))} on disk",
        f"- samples: {len(rows)}; member bytes: "
        + ", ".join(f"`{k}` {human(v)}" for k, v in kinds.items()),
    ]
    if (folder / schema.TRIALS_DIR).is_dir():
        n = len(list((folder / schema.TRIALS_DIR).glob("*.mcap")))
        lines.append(
            f"- `{schema.TRIALS_DIR}/`: {n} canonical synchronised trials as MCAP "
            "(Foxglove protobuf schemas)"
        )
    if (folder / schema.QUARANTINE).exists():
        lines.append(
            f"- `{schema.QUARANTINE}`: what was rejected and why, one JSON object per line"
        )
    return "\n".join(lines) + "\n"


# The Fields table: (member, what it holds), one row each.
FIELDS = (
    (
        schema.MEMBER_RGB,
        "front camera, JPEG as recorded (agents: `ego`, `cav1`…`cav4`, `uav1`…)",
    ),
    (
        schema.MEMBER_LIDAR,
        "float32 (N, 4) x, y, z, intensity in the agent's LiDAR frame "
        "(right-handed, x forward, z up); no pickle",
    ),
    (
        schema.MEMBER_META,
        "`scenario`, `trial_id`, `frame`, `t_ns`, `brake`, `brake_raw`, `action` "
        "(throttle, steer, speed, source extras); per agent `pose` (4×4 base_link → world), "
        "`speed` (m/s), `distance_m` to the ego, `lidar_mount` and `camera_mount` "
        "(4×4 sensor → base_link), `camera` intrinsics, `modalities`; `hazard` visibility "
        "counts, the hazard's box (`hazard_actor`) and every vehicle's boxes near the ego with "
        "each agent's LiDAR returns on them (`actors`) where the source has them",
    ),
    (
        schema.MEMBER_BRAKE,
        "`0` or `1`: the expert's (or driver's) brake decision at this frame",
    ),
)
# A row of the Fields table only where the samples carry depth, so a card without it is unchanged.
DEPTH_FIELD = (
    schema.MEMBER_DEPTH,
    "uint16 (H, W) depth in millimetres along the front camera's optical "
    f"axis, registered to `{schema.MEMBER_RGB}` (same mount and intrinsics), 0 = no return; "
    "no pickle",
)


TARGET_FIELDS = (
    (
        schema.MEMBER_TARGET_DEPTH,
        "train split only: uint16 (48, 64) depth in millimetres, the "
        "agent's LiDAR returns projected into its front camera, the nearest per cell of a grid "
        "over the image, 0 = no return; a training target, no model input; no pickle",
    ),
    (
        schema.MEMBER_TARGET_OCCUPANCY,
        "train split only: uint8 (3, 26, 16) counts of LiDAR returns of "
        "every agent the case keeps per 2.5 m cell of the ego's ground frame (x −5…60 m forward, "
        "y −20…20 m left), by height above that agent's ground: below 0.3 m (the road), 0.3–2.5 m "
        "(a vehicle's height), 2.5–8 m (walls, trees); a training target; no pickle",
    ),
)


def fields_section(rows: list[Mapping]) -> str:
    names = {n for r in rows for n in r["sizes"]}
    fields = list(FIELDS)
    if any(n.endswith(schema.DEPTH_SUFFIX) for n in names):
        fields.append(DEPTH_FIELD)
    if any(schema.member_modality_problem(n)[1] == schema.MODALITY_TARGET for n in names):
        fields += TARGET_FIELDS
    body = [[f"`{member}`", content] for member, content in fields]
    return "## Fields\n\n" + md.text(["member", "content"], body) + "\n"


def splits_section(parts: dict[str, list[Mapping]]) -> str:
    lines = ["## Splits", ""]
    for name, part in parts.items():
        s = scenario_stats(part)
        lines.append(
            f"- `{name}`: {s['trials']} trials, {s['frames']} frames, brake share "
            f"{100 * s['brake_share']:.1f} %"
        )
    if list(parts) == [UNSPLIT]:
        lines.append(
            "\nThis folder holds every ingested trial, unsplit. "
            "`mmcd-data split DATASET --case A|B|C|D` writes trial-level train/test case folders "
            "under `cases/` (split per scenario, seeded, stratified by braking, pinned in "
            "`manifests/`)."
        )
    return "\n".join(lines) + "\n"


LIDAR_TARGET_COUNTS = ("trials", "depth_trials", "occupancy_trials", "images_with_depth")
HAZARD_COUNTS = ("brake_frames", "ego_blind", "collab_sees_more")
HAZARD_INTRO = (
    "Hazard visibility (ground truth from the source, over brake frames that carry it): "
    "frames where the ego's sensors see the hazard actor not at all, and frames where a "
    "collaborator has more LiDAR returns on it than the ego."
)
GROUND_TRUTH_INTRO = (
    "Ground truth for the auxiliary perception targets (training only, "
    "docs/data-contract.md §3.3): frames whose `meta.json` carries the hazard's box "
    "(`hazard_actor`: the hazard targets) and every vehicle's boxes with each agent's "
    "LiDAR returns (`actors`: the vehicle targets). A source without them trains without "
    "those heads."
)
OPTIONAL_INTRO = (
    "Optional streams (docs/data-contract.md §3.6): per scenario, the trials whose "
    "samples carry depth (`{agent}.depth.npy`, registered to the camera) and the "
    "ground-truth boxes (`actors` in `meta.json`). A trial is kept or refused by its "
    "cameras or LiDARs, poses and action only; an optional stream that did not fit was "
    "left out of its trial, with a note in `quarantine.jsonl` naming the file, the topic "
    "and the reason (counted above)."
)
LIDAR_TARGET_INTRO = (
    "Training targets from the LiDAR (docs/data-contract.md §4.3, train split only): "
    "per scenario, the train trials whose samples carry a camera's depth map "
    "(`{agent}.target_depth.npy`) and the bird's-eye occupancy grid "
    "(`target_occupancy.npy`), and the share of the train split's camera images that "
    "have a depth map. A camera without a LiDAR on its agent, or without its mount or "
    "intrinsics, gets none; a sample without any agent's LiDAR no grid."
)


# The per-scenario count tables of the Creation section: the creation key, its counts, the
# paragraph before the table and the table's header.
COUNT_TABLES = (
    ("hazard_visibility", HAZARD_COUNTS, HAZARD_INTRO,
     ["scenario", "brake frames with counts", "ego sees none", "a collaborator sees more"]),
    ("ground_truth", GROUND_TRUTH_COUNTS, GROUND_TRUTH_INTRO,
     ["scenario", "frames", "with the hazard's box", "with every vehicle's boxes"]),
    ("optional_streams", OPTIONAL_COUNTS, OPTIONAL_INTRO,
     ["scenario", "trials", "with depth", "with ground-truth boxes"]),
    ("lidar_targets", LIDAR_TARGET_COUNTS, LIDAR_TARGET_INTRO,
     ["scenario", "train trials", "with depth", "with occupancy", "images with depth"]),
)  # fmt: skip


def creation_section(creation: Mapping[str, Any]) -> str:
    plain = [
        [f"`{k}`", format_value(v)]
        for k, v in creation.items()
        if k != "license" and k not in {key for key, *_ in COUNT_TABLES}
    ]
    out = "## Creation\n\n" + md.text(["setting", "value"], plain) + "\n"
    for key, counts, intro, header in COUNT_TABLES:
        if per_scenario := creation.get(key):
            lines = [[sc, *(c[k] for k in counts)] for sc, c in sorted(per_scenario.items())]
            out += f"\n{intro}\n\n" + md.text(header, lines) + "\n"
    return out


def lidar_target_counts(rows: list[Mapping]) -> dict[str, dict[str, Any]]:
    """Per scenario the `creation_section` counts of the LiDAR-derived targets in `rows`."""
    out = {}
    for scenario, part in by_scenario(rows).items():
        depth_trials, grid_trials, images, depths = set(), set(), 0, 0
        for r in part:
            depth = sum(n.endswith(schema.TARGET_DEPTH_SUFFIX) for n in r["sizes"])
            images += sum(n.endswith(schema.RGB_SUFFIX) for n in r["sizes"])
            depths += depth
            if depth:
                depth_trials.add(r["trial_id"])
            if schema.MEMBER_TARGET_OCCUPANCY in r["sizes"]:
                grid_trials.add(r["trial_id"])
        out[scenario] = {
            "trials": len({r["trial_id"] for r in part}),
            "depth_trials": len(depth_trials),
            "occupancy_trials": len(grid_trials),
            "images_with_depth": f"{100 * depths / images:.0f} %" if images else MISSING,
        }
    return out


def format_value(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return ", ".join(str(x) for x in v) if v else MISSING
    return MISSING if v is None else str(v)


# Line for line the card's section: each "\n" ends a line of the README.md it writes.
LIMITATIONS = (
    "## Limitations\n"
    "\n"
    "- Frames whose ego pose, action or a sensor of the ego has no message within the sync "
    "tolerance are\n"
    "  dropped and listed in the quarantine, never filled; collaborators are dropped per frame "
    "when out of\n"
    "  communication range or without a pose there, so the number of agents varies per frame.\n"
    "- LiDAR scans above the point budget are randomly subsampled "
    "(seeded by trial, agent and scan time).\n"
    "- Matched streams are recorded at the frame time: how far each source message was from it "
    "(at most\n"
    "  the sync tolerance) is not kept.\n"
    "- Labels are binary brake decisions thresholded from the recorded brake value; built-in "
    "scenarios are\n"
    "  synthetic (ray cast geometry, not photorealistic) and cover three accident-prone situations "
    "only.\n"
)


def write_card(
    dataset_dir: str | os.PathLike,
    rows: list[Mapping],
    title: str,
    creation: Mapping[str, Any],
    splits: Mapping[str, list[str]] | None = None,
) -> str:
    """Write `dataset_dir/README.md` and return its text."""
    folder = Path(dataset_dir)
    rows = sorted(rows, key=lambda r: r["key"])
    splits = splits or {UNSPLIT: [f"{schema.SHARDS_DIR}/*.tar"]}
    parts = split_rows(rows, splits)
    text = "\n".join(
        [
            front_matter(title, rows, parts, splits, str(creation.get("license", DEFAULT_LICENSE))),
            f"# {title}\n",
            "Multi-vehicle RGB + LiDAR driving frames with a binary brake label, for collaborative "
            "decision making (MMCD, Section IV). Each sample is one ego frame with the "
            "synchronised observations of the collaborators in communication range.\n",
            stats_table(rows) + "\n",
            structure_section(folder, rows, splits),
            fields_section(rows),
            splits_section(parts),
            creation_section(creation),
            LIMITATIONS,
        ]
    )
    write_text(folder / schema.DATASET_CARD, text)
    return text
