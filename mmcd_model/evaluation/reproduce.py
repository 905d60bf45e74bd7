"""`mmcd-model reproduce`: the paper's grid on our data → `results.md` (a table like the paper's
Table II: PS, then ADR and IR per scenario) and `results.json`.

Grids (paper §IV-A, §IV-B):
- `main`: the Case C teacher (MMCD with RGB + LiDAR), the Case D KD student, the Case A baseline,
  all collaborative, and the non-collaborative C-solo (what collaboration adds);
- `full`: cases A–D, collaborative and non-collaborative (`-solo`), plus the two RGB ablations on
  collaborative Case A (no self-attention; concatenation instead of cross-attention);
- `paper`: `full` plus the baselines STG and AML (mmcd_model.families.dispatch), written in the
  layout of the paper's Tables II / III (per setting the data holds: ground or aerial scenarios)
  and IV, V, with the improvement row w.r.t. STG computed from the rows
  (mmcd_model.evaluation.paper_tables). A run whose family is not in the checkout is a "not run"
  row with the reason.

Every grid also draws `results.png` from `results.json` (mmcd_model.evaluation.results_figure).

With `drive_trials` > 0 (8 by default) the rows then drive: `mmcd-model drive` of every trained
row's `best.pt` (MMCD of every case, AML, STG) beside the reference policies, `drive_trials`
fresh episodes per scenario of the data the simulator has (seed `drive_seed`, generate's default
sensors, with depth when STG drives), all in one lockstep run into `OUT/drive/` (docs/model.md
§12); its summary table is appended to `results.md`. A `drive.json` of the same settings and
weights is kept.

With `stress = True` each collaborative run also goes through `mmcd-model stress` (a teacher
together with the student it taught, which adds the switching policy) on its case's test split,
every `stress_stride`-th frame, into `OUT/stress/NAME/`; the overall tables are appended to
`results.md` (README "Stress").

Finished runs are reused: training resumes from `last.pt` with the same settings (a run whose
epochs are all done trains nothing; different settings are an error, never an overwrite), and a
`metrics.json` newer than its `best.pt` is kept. The table reports what was measured, in the
grid's order; it asserts no ranking.

`--seeds 0,1,2` trains and evaluates the grid once per seed (initial weights, data order,
augmentation) into `OUT/seed-N/` and writes `OUT/results.md` with the mean ± std (population
std over the seeds) of ADR and IR per scenario and overall, the paper's Table II value beside
each. The runs share one decoded cache (`OUT/cache`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_data.io import object_store
from mmcd_data.io.atomic import write_json, write_text
from mmcd_data.io.strict_json import to_plain
from mmcd_data.report import markdown
from mmcd_data.report.missing import MISSING, format_figure
from mmcd_data.sim.policies import REFERENCE_POLICIES
from mmcd_data.sim.sensors import CameraSpec, LidarSpec
from mmcd_model.data import cache as decoded_cache
from mmcd_model.data import loader
from mmcd_model.data.case_folder import open_split
from mmcd_model.evaluation import (
    drive,
    drive_report,
    drive_stats,
    evaluate,
    paper_tables,
    results_figure,
    stress,
    stress_report,
)
from mmcd_model.evaluation.metrics import format_size
from mmcd_model.evaluation.seeds import aggregate, mean_std, seeds_table
from mmcd_model.families import dispatch
from mmcd_model.nets.config import ModelConfig
from mmcd_model.nets.model import build_model
from mmcd_model.training import train
from mmcd_model.training.config import DEFAULT_PRESET
from mmcd_model.training.presets import load_preset, sizes_of
from mmcd_model.training.run_config import RUN

RESULTS_MD = "results.md"
RESULTS_JSON = "results.json"


@dataclass(frozen=True)
class RunSpec:
    name: str  # folder under --out
    case: str  # case folder under DATASET/cases
    label: str
    teacher: str | None = None  # name of the run whose best.pt teaches this one
    ablation: str | None = None
    family: str = "mmcd"  # mmcd_model.families.dispatch


def _collaborative(solo: bool) -> tuple[RunSpec, ...]:
    s = "-solo" if solo else ""
    return (
        RunSpec(f"A{s}", f"A{s}", "Case A"),
        RunSpec(f"B{s}", f"B{s}", "Case B"),
        RunSpec(f"C{s}", f"C{s}", "Case C (MMCD)"),
        RunSpec(f"D{s}", f"D{s}", "Case D (KD student)", teacher=f"C{s}"),
    )


GRIDS = {
    "main": (
        RunSpec("C", "C", "Case C (MMCD teacher)"),
        RunSpec("D", "D", "Case D (KD student)", teacher="C"),
        RunSpec("A", "A", "Case A (RGB baseline)"),
        RunSpec("C-solo", "C-solo", "Case C solo (no collaboration)"),
    ),
    "full": (
        *_collaborative(True),
        *_collaborative(False),
        RunSpec(
            "A-no_self_attention",
            "A",
            "Case A without self-attention",
            ablation="no_self_attention",
        ),
        RunSpec("A-concat", "A", "Case A, concatenation aggregator", ablation="concat"),
    ),
}
# The paper's Tables II–V: `full` and the two baselines (COOPERNAUT is the collaborative Case B
# run). STG reads RGB-D of every vehicle (collaborative Case A's cameras); AML trains on D-solo
# (RGB + LiDAR in training, RGB at test, one vehicle).
GRIDS["paper"] = (
    *GRIDS["full"],
    RunSpec("STG", "A", "STG", family="stg"),
    RunSpec("AML", "D-solo", "AML", family="aml"),
)


@dataclass(frozen=True)
class ReproduceConfig:
    data: str  # the dataset folder (holding cases/)
    out: str = "runs"
    preset: str = DEFAULT_PRESET
    grid: str = "main"
    epochs: int | None = None
    workers: int | None = None
    device: str = "auto"
    stress: bool = False  # also run `mmcd-model stress` on the runs
    stress_stride: int = 4  # ... on every k-th test frame (see BENCHMARKS "Stress" for its time)
    seeds: tuple[int, ...] = (0,)
    val_pin: str | None = None  # validation pin for every run (mmcd_model.training.validation)
    preset_set: tuple[str, ...] = ()  # KEY=VALUE settings over the preset, for every run
    drive_trials: int = 8  # closed-loop episodes per scenario for the rows that drive; 0: none
    drive_seed: int = drive.DRIVE_SEED  # the episodes' trials: a seed no training set uses
    drive_workers: int = 1  # processes of the closed loop, one trial each
    # the episodes' traffic and sensors; None: `mmcd-data generate`'s (drive.DriveConfig's)
    drive_background: int | None = None
    drive_lidar: LidarSpec | None = None
    drive_camera: CameraSpec | None = None

    def __post_init__(self) -> None:
        if self.grid not in GRIDS:
            raise UserError(f"grid must be one of {', '.join(GRIDS)}, not {self.grid!r}")
        if self.stress_stride < 1:
            raise UserError(f"stress_stride must be ≥ 1, got {self.stress_stride}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise UserError(f"seeds must be distinct and at least one, got {self.seeds}")
        if self.drive_trials < 0 or self.drive_workers < 1:
            raise UserError(
                f"drive_trials must be ≥ 0 and drive_workers ≥ 1, got {self.drive_trials} and "
                f"{self.drive_workers}"
            )


def run(cfg: ReproduceConfig) -> dict:
    out = Path(cfg.out)
    # DATASET/cases, a folder or an s3:// prefix: every run reads its case through object_store
    # (docs/data-contract.md §5), and outputs name it as the user gave it
    cases = object_store.join(cfg.data, schema.CASES_DIR)
    grid = GRIDS[cfg.grid]
    missing = sorted({s.case for s in grid if not object_store.exists(case_path(cases, s.case))})
    if missing:
        flags = " ".join(
            f"--case {m.removesuffix('-solo')}{' --solo' if m.endswith('-solo') else ''}"
            for m in missing
        )
        raise UserError(
            f"{cases}: no case folder {', '.join(missing)}; run `mmcd-data split {cfg.data} ...` "
            f"for each ({flags})"
        )
    if len(cfg.seeds) == 1:
        return run_seed(cfg, grid, cases, out, cfg.seeds[0])
    per_seed = {
        seed: run_seed(
            cfg, grid, cases, out / f"seed-{seed}", seed, cache=decoded_cache.cache_root(None, out)
        )
        for seed in cfg.seeds
    }
    summary = {
        "preset": cfg.preset,
        **({"preset_set": list(cfg.preset_set)} if cfg.preset_set else {}),
        "grid": cfg.grid,
        "data": cfg.data,
        "seeds": list(cfg.seeds),
        "runs": aggregate(per_seed, grid),
        "run_order": [s.name for s in grid],
    }
    drives = [per_seed[seed]["drive"] for seed in cfg.seeds]
    summary["drive"] = {str(seed): per_seed[seed]["drive"] for seed in cfg.seeds}
    write_json(out / RESULTS_JSON, to_plain(summary))
    table = (
        paper_tables.markdown(summary, grid) if cfg.grid == "paper" else seeds_table(summary, grid)
    )
    table += drive_section(drives, summary["runs"], out)
    write_text(out / RESULTS_MD, table)
    results_figure.write(out / RESULTS_JSON, out / results_figure.FIGURE)
    print(table)
    return summary


def run_seed(
    cfg: ReproduceConfig, grid, cases: str, out: Path, seed: int, cache: Path | None = None
) -> dict:
    results = {}
    for spec in grid:
        results[spec.name] = run_one(
            cfg, spec, cases, out, seed, decoded_cache.cache_root(cache, out)
        )
    summary = {
        "preset": cfg.preset,
        **({"preset_set": list(cfg.preset_set)} if cfg.preset_set else {}),
        "grid": cfg.grid,
        "data": cfg.data,
        "seed": seed,
        "runs": results,
        "run_order": [s.name for s in grid],
        "paper_size_ps_bytes": paper_size_ps(cfg, grid, cases),
    }
    summary["drive"] = drive_runs(cfg, grid, results, out)
    stressed = stress_runs(cfg, grid, cases, out, seed) if cfg.stress else {}
    summary["stress"] = {
        name: str(out / STRESS_DIR / name / stress_report.STRESS_JSON) for name in stressed
    }
    write_json(out / RESULTS_JSON, to_plain(summary))
    if cfg.grid == "paper":
        table = paper_tables.markdown(
            summary | {"seeds": [seed], "runs": aggregate({seed: summary}, grid)}, grid
        )
        table += "".join(line + "\n" for line in heads_off_lines(results, grid))
    else:
        table = results_table(summary, grid)
    table += drive_section([summary["drive"]], results, out)
    table += "".join("\n" + stress_report.markdown(r, level=2) for r in stressed.values())
    write_text(out / RESULTS_MD, table)
    results_figure.write(out / RESULTS_JSON, out / results_figure.FIGURE)
    print(table)
    return summary


def run_one(
    cfg: ReproduceConfig, spec: RunSpec, cases: str, out: Path, seed: int, cache: Path
) -> dict:
    folder = out / spec.name
    teacher = str(out / spec.teacher / "best.pt") if spec.teacher else None
    extra = {"val_pin": cfg.val_pin} if cfg.val_pin else {}
    fit = train.fit_config(
        case_path(cases, spec.case),
        str(folder),
        cfg.preset,
        epochs=cfg.epochs,
        workers=cfg.workers,
        teacher=teacher,
        ablation=spec.ablation,
        resume=True,
        device=cfg.device,
        seed=seed,
        cache=str(cache),
        family=spec.family,
        preset_set=cfg.preset_set,
        **extra,
    )
    identity = {
        "label": spec.label,
        "case": spec.case,
        "teacher": spec.teacher,
        "ablation": spec.ablation,
        "family": spec.family,
    }
    try:
        family = dispatch.family(spec.family)
        print(f"== {spec.label}: fit {case_path(cases, spec.case)} → {folder}", flush=True)
        family.fit(fit)
    except (
        dispatch.FamilyUnavailable
    ) as e:  # its module or its data is not there: said, never invented
        print(f"== {spec.label}: not run ({e})", flush=True)
        return identity | {"not_run": str(e)}
    metrics = folder / evaluate.METRICS_FILE
    test = case_path(cases, spec.case, "test")
    if not _fresh(metrics, folder / "best.pt", test):
        print(f"== {spec.label}: eval on {test}", flush=True)
        family.evaluate(
            evaluate.EvalConfig(
                ckpt=str(folder / "best.pt"),
                data=str(test),
                out=str(metrics),
                workers=fit.train.workers,
                device=cfg.device,
            )
        )
    result = json.loads(metrics.read_text())
    return (
        identity
        | heads_off(folder)
        | {
            "metrics": str(metrics),
            "overall": result["overall"],
            "scenarios": result["scenarios"],
            "ps_bytes": result["ps_bytes"],
            "ps_bytes_total": result["ps_bytes_total"],
            "samples_per_s": result["samples_per_s"],
        }
    )


def heads_off(folder: Path) -> dict:
    """{"aux_off": head → why, "aux_trained": the heads it trained} when the run switched heads
    off for want of their targets (its config.json says so,
    mmcd_model.training.prepare.usable_aux); else {}, as runs had before."""
    config = RUN.read(folder, missing_ok=True) or {}
    off = config.get("aux_off")
    if not off:
        return {}
    active = config.get("aux_active") or {}
    trained = [h for h, w in active.items() if isinstance(w, (int, float)) and w > 0]
    return {"aux_off": off, "aux_trained": trained}


def heads_off_lines(runs: dict, grid) -> list[str]:
    """The results' note on the runs that trained without some of the preset's heads, and with
    which heads they trained instead (the LiDAR's depth head, where the preset says so)."""
    lines = []
    for spec in grid:
        run = runs.get(spec.name, {})
        off = run.get("aux_off") or {}
        for reason in sorted(set(off.values())):
            heads = ", ".join(h for h, r in off.items() if r == reason)
            lines.append(f"- {run['label']}: auxiliary heads {heads} off: {reason}")
        if off:
            trained = ", ".join(run.get("aux_trained") or []) or "none"
            lines.append(f"- {run['label']}: auxiliary heads trained: {trained}")
    return ["", "Trained without some of the preset's heads:", *lines] if lines else []


def case_path(cases: str, case: str, split: str | None = None) -> str:
    """DATASET/cases/CASE[/SPLIT]: a local path, or a URL under an s3:// dataset."""
    return object_store.join(cases, f"{case}/{split}" if split else case)


STRESS_DIR = "stress"


def stress_runs(cfg: ReproduceConfig, grid, cases: str, out: Path, seed: int) -> dict[str, dict]:
    """`mmcd-model stress` on each collaborative run that is not a student (a student goes with
    its teacher); a stress.json newer than its checkpoints and made with the same settings is
    kept."""
    done = {}
    for spec in grid:
        if (
            spec.teacher or schema.case(spec.case).solo or spec.family != "mmcd"
        ):  # stress perturbs MMCD's messages
            continue
        pupil = next((s for s in grid if s.teacher == spec.name), None)
        scfg = stress.StressConfig(
            ckpt=str(out / spec.name / "best.pt"),
            data=case_path(cases, spec.case, "test"),
            out=str(out / STRESS_DIR / spec.name),
            student=str(out / pupil.name / "best.pt") if pupil else None,
            seed=seed,
            frame_stride=cfg.stress_stride,
            device=cfg.device,
        )
        saved = Path(scfg.out) / stress_report.STRESS_JSON
        ckpts = [Path(scfg.ckpt)] + ([Path(scfg.student)] if scfg.student else [])
        if _stress_fresh(saved, ckpts, scfg):
            done[spec.name] = json.loads(saved.read_text())
            continue
        print(
            f"== {spec.label}: stress on {scfg.data}"
            + (f" with student {pupil.name}" if pupil else ""),
            flush=True,
        )
        done[spec.name] = to_plain(stress.run(scfg))
    return done


DRIVE_DIR = "drive"


def drive_runs(cfg: ReproduceConfig, grid, results: dict, out: Path) -> dict:
    """The closed loop of the rows that drive, beside the reference policies, into OUT/drive/:
    what `results.json` keeps of it ({"json", "labels": drive label → run name}, or
    {"skipped": why} when nothing drives)."""
    if cfg.drive_trials == 0:
        return {"skipped": "--drive-trials 0"}
    known = set(schema.SCENARIOS)
    held = {sc for r in results.values() for sc in r.get("scenarios", {})}
    scenarios = tuple(sorted(held & known, key=schema.scenario_sort_key))
    if not scenarios:
        why = f"the built-in simulator has none of the data's scenarios ({', '.join(sorted(held))})"
        print(f"== closed loop: not driven: {why}", flush=True)
        return {"skipped": why}
    ckpts, names = [], {}
    for spec in grid:
        if results[spec.name].get("not_run"):
            continue
        path = str(out / spec.name / "best.pt")
        ckpts.append(path)
        names[path] = spec.name
    dcfg = drive.DriveConfig(
        out=str(out / DRIVE_DIR),
        policies=REFERENCE_POLICIES,
        ckpts=tuple(ckpts),
        scenarios=scenarios,
        trials=cfg.drive_trials,
        seed=cfg.drive_seed,
        device=cfg.device,
        workers=cfg.drive_workers,
        background=cfg.drive_background,
        lidar=cfg.drive_lidar,
        camera=cfg.drive_camera,
        # STG's detector reads every camera's depth; rendering it draws nothing else
        depth=any(s.family == "stg" and s.name in names.values() for s in grid),
    )
    result = drive.saved_result(dcfg)
    if result is None:
        print(f"== closed loop: {len(ckpts)} models and the reference policies → {dcfg.out}")
        result = to_plain(drive.run(dcfg))
    labels = {
        p["label"]: names.get(p["ckpt"], p["label"]) for p in result["policies"]
    }  # a reference policy keeps its name
    return {"json": str(Path(dcfg.out) / drive_report.DRIVE_JSON), "labels": labels}


def drive_section(drives: list[dict], runs: dict, out: Path) -> str:
    """The closed-loop table of `out`/results.md: the reference policies, then every row that
    drove, its episodes pooled over the seeds of `drives` (one entry per seed, as `drive_runs`
    returns), with the spread of its failure rate over the seeds when there are several."""
    driven = [d for d in drives if "json" in d]
    if not driven:
        skipped = drives[0].get("skipped", "") if drives else ""
        return f"\n## Closed loop\n\nNot driven: {skipped}.\n" if skipped else ""
    episodes, per_seed = [], []
    saved = [json.loads(Path(d["json"]).read_text()) for d in driven]
    for d, run in zip(driven, saved, strict=True):
        rows = [{**e, "policy": d["labels"][e["policy"]]} for e in run["episodes"]]
        episodes += rows
        per_seed.append(drive_stats.aggregate(rows, list(d["labels"].values())))
    names = list(driven[0]["labels"].values())
    pooled = drive_stats.aggregate(episodes, names)
    display = {n: runs[n]["label"] if n in runs else f"`{n}`" for n in names}
    labels = list(display.values())
    for n in names:  # the full grid labels a case and its solo run alike: the run's name tells
        if labels.count(display[n]) > 1:
            display[n] += f" (`{n}`)"
    spread = None
    if len(driven) > 1:
        spread = {}
        for n in names:
            failures = [
                drive_report.failure_rate(a[n][drive_stats.OVERALL]["all"]) for a in per_seed
            ]
            st = mean_std([f["rate"] for f in failures])
            spread[display[n]] = (
                MISSING if st["mean"] is None else f"{st['mean']:.2f} ± {st['std']:.2f}"
            )
    scenarios = [s for s in pooled[names[0]] if s != drive_stats.OVERALL]
    trials, seed = saved[0]["config"]["trials"], saved[0]["seed"]
    which = "trial 0" if trials == 1 else f"trials 0–{trials - 1}"
    tables = [
        Path(d["json"]).with_name(drive_report.DRIVE_MD).relative_to(out).as_posix() for d in driven
    ]
    lines = [
        "",
        "## Closed loop",
        "",
        f"`mmcd-model drive` on {which} of every scenario at seed {seed} (the odd "
        "ones accident-prone), each policy driving until it collides, clears the conflict zone "
        "or times out (docs/generator.md §11)"
        + (f", over {len(driven)} training seeds, pooled" if len(driven) > 1 else "")
        + ". Success / collision / timeout counts: per scenario of its accident-prone episodes, "
        "then of all accident-prone and all normal ones; failure = collision or timeout. All "
        "figures: " + ", ".join(f"`{t}`" for t in tables) + ".",
        "",
        *drive_report.summary_table([(display[n], pooled[n]) for n in names], scenarios, spread),
    ]
    return "\n".join(lines) + "\n"


def _stress_fresh(saved: Path, ckpts: list[Path], scfg) -> bool:
    if not saved.exists() or any(saved.stat().st_mtime < c.stat().st_mtime for c in ckpts):
        return False
    try:
        config = json.loads(saved.read_text()).get("config", {})
    except ValueError:
        return False
    return config == to_plain(stress.summary_config(scfg))


def _fresh(metrics: Path, ckpt: Path, test: str) -> bool:
    if not metrics.exists() or metrics.stat().st_mtime < ckpt.stat().st_mtime:
        return False
    try:
        return json.loads(metrics.read_text()).get("data") == str(test)
    except ValueError:
        return False


def paper_size_ps(cfg: ReproduceConfig, grid, cases: str) -> dict[str, int]:
    """PS of the paper-size models (224 px, 2048 → 512 → 128 keypoints), measured on the real
    `collaborator_message` of one test frame: what the paper's Table II column reports. It
    depends on the sizes only, not on the weights, so an untrained model is enough."""
    sizes = sizes_of(load_preset("paper").model)
    collaborative = [s for s in grid if not schema.case(s.case).solo and s.family == "mmcd"]
    if not collaborative:
        return {}
    widest = max(collaborative, key=lambda s: len(schema.case(s.case).test))  # C: both messages
    split = open_split(case_path(cases, widest.case, "test"))
    mods = split.modalities
    mcfg = ModelConfig.for_case(split.case, "test", **sizes)
    model = build_model(mcfg).eval()
    for batch in loader.eval_batches(split.shards[:1], loader.spec_for(mcfg), 1, 0):
        with torch.no_grad():
            message = evaluate.collaborator_message(model, batch)
        if message and message["agent"] > 0:
            return {m: message["sizes"][m] for m in sorted(mods)}
    return {}


def _cell(v) -> str:
    return format_figure(v, ".4f")


def results_table(summary: dict, grid) -> str:
    runs = summary["runs"]
    scenarios = sorted(
        {sc for r in runs.values() for sc in r.get("scenarios", {})}, key=schema.scenario_sort_key
    )
    head = [
        "Approach",
        "Collab.",
        "Train",
        "Test",
        "PS",
        *[f"{s} {m}" for s in scenarios for m in ("ADR", "IR")],
        "all ADR",
        "all IR",
    ]
    lines = [
        f"# Results: preset `{summary['preset']}`"
        + "".join(f" `--set {t}`" for t in summary.get("preset_set", []))
        + f", grid `{summary['grid']}`, data `{summary['data']}`",
        "",
        "ADR = recall of brake frames, IR = accuracy over all test frames, PS = bytes of one "
        "collaborator's message as measured (KiB = 1024 B, the paper's KB).",
        "",
    ]
    rows = []
    for spec in grid:
        r = runs[spec.name]
        case = schema.case(spec.case)
        if r.get("not_run"):
            rows.append([r["label"], f"not run: {r['not_run']}"])
            continue
        ps = format_size(r["ps_bytes_total"]) if r["ps_bytes_total"] else MISSING
        row = [r["label"], "no" if case.solo else "yes", _mods(case.train), _mods(case.test), ps]
        for sc in scenarios:
            m = r["scenarios"].get(sc, {})
            row += [_cell(m.get("adr")), _cell(m.get("ir"))]
        row += [_cell(r["overall"]["adr"]), _cell(r["overall"]["ir"])]
        rows.append(row)
    lines += markdown.table(head, rows)
    paper = summary.get("paper_size_ps_bytes") or {}
    if paper:
        sizes = ", ".join(f"{m} {format_size(b)} ({b} B)" for m, b in paper.items())
        lines += ["", f"Message size at the paper's model sizes (measured the same way): {sizes}."]
    frames = {sc: m["n"] for r in runs.values() for sc, m in r.get("scenarios", {}).items()}
    lines += [
        "",
        "Test frames per scenario: "
        + ", ".join(f"{k} {v}" for k, v in sorted(frames.items()))
        + ".",
    ]
    lines += heads_off_lines(runs, grid)
    return "\n".join(lines) + "\n"


def _mods(mods: frozenset[str]) -> str:
    return " + ".join(
        m.replace("rgb", "RGB").replace("lidar", "LiDAR") for m in sorted(mods, reverse=True)
    )
