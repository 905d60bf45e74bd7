"""`mmcd-model fit / eval / reproduce / stress`: typer options → the module's frozen config →
`run(cfg)`.

Defaults are the config dataclasses' (FitConfig, EvalConfig, ReproduceConfig, StressConfig), read
from their modules' sources by cli/defaults.py: importing those modules loads torch, which
`--help` should not wait for. An option a preset sets (a field of FitConfig's [train] settings,
`TrainSettings`) shows "the preset's" and is passed only when given, so the preset decides.
`--loader-workers` is the loader's worker processes; `--workers` means processes of
`mmcd-data generate / ingest` only (docs/cli.md §1).
"""

from __future__ import annotations

from pathlib import Path

import typer

from cli.command import progress_option
from cli.dataset_paths import dataset_option
from cli.defaults import declared, given
from cli.errors import UserError

FIT = "mmcd_model.training.config"
EVALUATE = "mmcd_model.evaluation.evaluate"
REPRODUCE = "mmcd_model.evaluation.reproduce"
STRESS = "mmcd_model.evaluation.stress"
DRIVE = "mmcd_model.evaluation.drive"
PRESETS = "the preset's"  # shown for an option the preset sets unless it is given


def preset_set_option():
    """`--set KEY=VALUE` (fit, reproduce): settings over the preset file, checked as its lines."""
    return typer.Option(
        [],
        "--set",
        metavar="KEY=VALUE",
        help="a setting over the preset, dotted as its TOML nests it, e.g. epochs=3, aux.cell=0 or "
        "kd.alpha=0.25 (repeatable); a [train] key that the preset's [train.per_case.X] table "
        "sets for case X is set there, e.g. train.per_case.C.val_trials=2, or by its own option "
        "(--val-trials)",
    )


def fit(
    data: str = dataset_option(
        "case folder, e.g. DATASET/cases/C (the case decides the modalities)", "CASE"
    ),
    out: str = typer.Option(..., help="run folder (local): last.pt, best.pt, log.csv, plots"),
    preset: str = typer.Option(
        declared(FIT, "FitConfig.preset"), help="cpu, paper, or a preset TOML file"
    ),
    preset_set: list[str] = preset_set_option(),
    teacher: Path | None = typer.Option(
        declared(FIT, "FitConfig.teacher"),
        help="teacher checkpoint: distil an RGB student (case D)",
    ),
    resume: bool = typer.Option(
        declared(FIT, "FitConfig.resume"), help="continue the run in --out from its last.pt"
    ),
    epochs: int | None = typer.Option(None, show_default=PRESETS, help="training epochs"),
    loader_workers: int | None = typer.Option(
        None,
        show_default=PRESETS,
        help="loader worker processes per rank, for evaluation (training reads the cache)",
    ),
    ablation: str | None = typer.Option(
        declared(FIT, "FitConfig.ablation"), help="no_self_attention or concat (paper ablations)"
    ),
    rgb_weights: Path | None = typer.Option(
        declared(FIT, "FitConfig.rgb_weights"),
        help="torchvision resnet18 state dict for the RGB trunk",
    ),
    seed: int = typer.Option(
        declared(FIT, "FitConfig.seed"), help="seed of the initial weights and the data order"
    ),
    device: str = typer.Option(declared(FIT, "FitConfig.device"), help="auto, cpu, cuda"),
    brake_weight: str | None = typer.Option(
        None,
        show_default=PRESETS,
        help="weight of brake frames in the loss: a number, 'balanced' or 'balanced_per_scenario'",
    ),
    cache: Path | None = typer.Option(
        declared(FIT, "FitConfig.cache"),
        show_default="OUT/cache",
        help="decoded-cache folder (shared runs may share it)",
    ),
    val_pin: Path | None = typer.Option(None, show_default=PRESETS, help="validation pin to reuse"),
    val_trials: int | None = typer.Option(
        None,
        show_default=PRESETS,
        help="train trials per scenario held out for validation; 0 = none, "
        "best.pt is then the last epoch",
    ),
    family: str | None = typer.Option(
        None,
        show_default=PRESETS,
        help="model family: mmcd, aml (the AML baseline, on case D-solo) or stg",
    ),
    progress: bool | None = progress_option(),
) -> None:
    """Train a teacher / plain model (BCE) or, with --teacher, an RGB student by distillation."""
    from mmcd_data.io.object_store import is_url
    from mmcd_model.families import dispatch
    from mmcd_model.training import train

    if is_url(out):  # typer would otherwise make s3://b/p the local folder s3:/b/p
        raise UserError(f"{out}: --out is a local run folder; --data may be an s3:// case folder")
    cfg = train.fit_config(
        data,
        out,
        preset,
        epochs=epochs,
        workers=loader_workers,
        preset_set=tuple(preset_set),
        teacher=str(teacher) if teacher else None,
        resume=resume,
        ablation=ablation,
        rgb_weights=str(rgb_weights) if rgb_weights else None,
        seed=seed,
        device=device,
        cache=str(cache) if cache else None,
        **given(
            brake_weight=None if brake_weight is None else train.parse_brake_weight(brake_weight),
            val_pin=None if val_pin is None else str(val_pin),
            val_trials=val_trials,
            family=family,
        ),
    )
    dispatch.fit(cfg)


def evaluate(
    ckpt: Path = typer.Option(..., help="checkpoint, e.g. runs/student/best.pt"),
    data: str = dataset_option("test split of a case, e.g. DATASET/cases/D/test", "SPLIT"),
    out: Path | None = typer.Option(
        None, show_default="metrics.json beside the checkpoint", help="metrics file"
    ),
    batch_size: int = typer.Option(
        declared(EVALUATE, "EvalConfig.batch_size"), help="frames per forward pass"
    ),
    loader_workers: int = typer.Option(
        declared(EVALUATE, "EvalConfig.workers"), help="loader worker processes"
    ),
    device: str = typer.Option(declared(EVALUATE, "EvalConfig.device"), help="auto, cpu, cuda"),
    progress: bool | None = progress_option(),
) -> None:
    """Evaluate a checkpoint of any model family: ADR, IR per scenario and PS → metrics.json."""
    from mmcd_model.evaluation import evaluate as ev
    from mmcd_model.families import dispatch

    dispatch.evaluate_checkpoint(
        ev.EvalConfig(
            ckpt=str(ckpt),
            data=data,
            out=str(out) if out else None,
            batch_size=batch_size,
            workers=loader_workers,
            device=device,
        )
    )


def reproduce(
    data: str = dataset_option("dataset holding cases/", "DATASET"),
    out: Path = typer.Option(
        declared(REPRODUCE, "ReproduceConfig.out"), help="folder of the runs and results.md"
    ),
    preset: str = typer.Option(
        declared(REPRODUCE, "ReproduceConfig.preset"), help="cpu, paper, or a preset TOML file"
    ),
    preset_set: list[str] = preset_set_option(),
    grid: str = typer.Option(
        declared(REPRODUCE, "ReproduceConfig.grid"),
        help="main (teacher C, student D, baseline A), full (A–D × collab/solo + "
        "ablations) or paper (full + STG and AML, in the layout of the paper's Tables II–V)",
    ),
    epochs: int | None = typer.Option(None, show_default=PRESETS, help="training epochs"),
    loader_workers: int | None = typer.Option(
        None, show_default=PRESETS, help="loader worker processes of every run"
    ),
    device: str = typer.Option(
        declared(REPRODUCE, "ReproduceConfig.device"), help="auto, cpu, cuda"
    ),
    stress: bool = typer.Option(
        declared(REPRODUCE, "ReproduceConfig.stress"),
        help="also run `mmcd-model stress` on the runs; tables go into results.md",
    ),
    stress_stride: int = typer.Option(
        declared(REPRODUCE, "ReproduceConfig.stress_stride"),
        help="stress on every k-th test frame of each trial",
    ),
    seeds: str = typer.Option(
        ",".join(str(s) for s in declared(REPRODUCE, "ReproduceConfig.seeds")),
        help="comma-separated seeds, e.g. 0,1,2: one grid per seed and mean ± std",
    ),
    val_pin: Path | None = typer.Option(
        None,
        show_default=PRESETS,
        help="validation pin for every run (e.g. manifests/splits/builtin-seed0-val.json)",
    ),
    drive_trials: int = typer.Option(
        declared(REPRODUCE, "ReproduceConfig.drive_trials"),
        help="closed-loop episodes per scenario for every row that drives, beside the reference "
        "policies (mmcd-model drive, generate's default sensors); 0 = no closed loop",
    ),
    drive_seed: int = typer.Option(
        declared(DRIVE, "DRIVE_SEED"), help="seed of the closed loop's trials (as generate's)"
    ),
    drive_workers: int = typer.Option(
        declared(REPRODUCE, "ReproduceConfig.drive_workers"),
        help="closed-loop worker processes, one trial each",
    ),
    progress: bool | None = progress_option(),
) -> None:
    """Train and evaluate the paper's grid on DATASET; write results.md and results.json."""
    from mmcd_model.evaluation import reproduce as rp

    try:
        seed_list = tuple(int(s) for s in seeds.split(","))
    except ValueError:
        raise UserError(f"--seeds must be comma-separated integers, not {seeds!r}") from None
    rp.run(
        rp.ReproduceConfig(
            data=data,
            out=str(out),
            preset=preset,
            preset_set=tuple(preset_set),
            grid=grid,
            epochs=epochs,
            workers=loader_workers,
            device=device,
            stress=stress,
            stress_stride=stress_stride,
            seeds=seed_list,
            val_pin=str(val_pin) if val_pin else None,
            drive_trials=drive_trials,
            drive_seed=drive_seed,
            drive_workers=drive_workers,
        )
    )


# One docstring line: typer's command list shows its line breaks as they are.
def stress(
    ckpt: Path = typer.Option(..., help="checkpoint, e.g. runs/C/best.pt (the teacher)"),
    data: str = dataset_option(
        "test split of the checkpoint's case, e.g. DATASET/cases/C/test", "SPLIT"
    ),
    out: Path = typer.Option(
        ..., help="folder for stress.json, stress.md and one PNG per perturbation"
    ),
    student: Path | None = typer.Option(
        None, help="an RGB-only KD student: adds its rows and the switching policy"
    ),
    seed: int = typer.Option(
        declared(STRESS, "StressConfig.seed"), help="seed of the perturbation draws"
    ),
    perturbation: list[str] | None = typer.Option(
        None,
        show_default="all of them",
        help="lidar_failure, dropout, pose_translation, pose_yaw, latency, link, compression "
        "(repeatable)",
    ),
    frame_stride: int = typer.Option(
        declared(STRESS, "StressConfig.frame_stride"),
        help="evaluate every k-th frame of each trial (faster)",
    ),
    batch_size: int = typer.Option(
        declared(STRESS, "StressConfig.batch_size"), help="frames per forward pass"
    ),
    device: str = typer.Option(declared(STRESS, "StressConfig.device"), help="auto, cpu, cuda"),
    progress: bool | None = progress_option(),
) -> None:
    """A checkpoint under LiDAR failure, dropout, pose noise, latency, compressed messages."""
    from mmcd_model.evaluation import perturb
    from mmcd_model.evaluation import stress as st

    names = tuple(perturbation) if perturbation else tuple(perturb.PERTURBATIONS)
    st.run(
        st.StressConfig(
            ckpt=str(ckpt),
            data=data,
            out=str(out),
            student=str(student) if student else None,
            seed=seed,
            perturbations=names,
            frame_stride=frame_stride,
            batch_size=batch_size,
            device=device,
        )
    )
