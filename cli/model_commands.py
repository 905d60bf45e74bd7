"""`mmcd-model fit / eval / reproduce`: typer options → the module's frozen config → `run(cfg)`."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.errors import UserError, one_line_errors


def fit(
    data: str = typer.Option(
        ...,
        help="case folder, e.g. DATASET/cases/C or s3://bucket/ds/cases/C "
        "(the case decides the modalities)",
    ),
    out: str = typer.Option(..., help="run folder (local): last.pt, best.pt, log.csv, plots"),
    preset: str = typer.Option("cpu", help="cpu, paper, or a preset TOML file"),
    teacher: Path | None = typer.Option(
        None, help="teacher checkpoint: distil an RGB student (case D)"
    ),
    resume: bool = typer.Option(False, help="continue the run in --out from its last.pt"),
    epochs: int | None = typer.Option(None, help="override the preset's epochs"),
    workers: int | None = typer.Option(None, help="loader workers per rank (override the preset)"),
    ablation: str | None = typer.Option(None, help="no_self_attention or concat (paper ablations)"),
    rgb_weights: Path | None = typer.Option(
        None, help="torchvision resnet18 state dict for the RGB trunk"
    ),
    seed: int = typer.Option(0, help="seed of the initial weights and the data order"),
    device: str = typer.Option("auto", help="auto, cpu, cuda"),
    brake_weight: str | None = typer.Option(
        None,
        help="weight of brake frames in the loss: a number, 'balanced' or 'balanced_per_scenario' "
        "(overrides the preset)",
    ),
    cache: Path | None = typer.Option(
        None, help="decoded-cache folder (default OUT/cache; shared runs may share it)"
    ),
    val_pin: Path | None = typer.Option(
        None, help="validation pin to reuse (overrides the preset's)"
    ),
    val_trials: int | None = typer.Option(
        None,
        help="train trials per scenario held out for validation (overrides the preset); 0 = none, "
        "best.pt is then the last epoch",
    ),
    family: str | None = typer.Option(
        None,
        help="model family: mmcd, aml (the AML baseline, on case D-solo) or stg "
        "(overrides the preset)",
    ),
) -> None:
    """Train a teacher / plain model (BCE) or, with --teacher, an RGB student by distillation."""
    from mmcd_data.object_store import is_url
    from mmcd_model.families import dispatch
    from mmcd_model.training import train

    with one_line_errors():
        if is_url(out):  # typer would otherwise make s3://b/p the local folder s3:/b/p
            raise UserError(
                f"{out}: --out is a local run folder; --data may be an s3:// case folder"
            )
        cfg = train.fit_config(
            data,
            out,
            preset,
            epochs=epochs,
            workers=workers,
            teacher=str(teacher) if teacher else None,
            resume=resume,
            ablation=ablation,
            rgb_weights=str(rgb_weights) if rgb_weights else None,
            seed=seed,
            device=device,
            cache=str(cache) if cache else None,
            **(
                {}
                if brake_weight is None
                else {"brake_weight": train.parse_brake_weight(brake_weight)}
            ),
            **({} if val_pin is None else {"val_pin": str(val_pin)}),
            **({} if val_trials is None else {"val_trials": val_trials}),
            **({} if family is None else {"family": family}),
        )
        dispatch.fit(cfg)


def evaluate(
    ckpt: Path = typer.Option(..., help="checkpoint, e.g. runs/student/best.pt"),
    data: str = typer.Option(
        ..., help="test split of a case, e.g. DATASET/cases/D/test or s3://bucket/ds/cases/D/test"
    ),
    out: Path | None = typer.Option(
        None, help="metrics file (default: metrics.json beside the checkpoint)"
    ),
    batch_size: int = typer.Option(16, help="frames per forward pass"),
    workers: int = typer.Option(0, help="loader workers"),
    device: str = typer.Option("auto", help="auto, cpu, cuda"),
) -> None:
    """Evaluate a checkpoint of any model family: ADR, IR per scenario and PS → metrics.json."""
    from mmcd_model.evaluation import evaluate as ev
    from mmcd_model.families import dispatch

    with one_line_errors():
        dispatch.evaluate_checkpoint(
            ev.EvalConfig(
                ckpt=str(ckpt),
                data=str(data),
                out=str(out) if out else None,
                batch_size=batch_size,
                workers=workers,
                device=device,
            )
        )


def reproduce(
    data: Path = typer.Option(..., help="dataset folder holding cases/"),
    out: Path = typer.Option(Path("runs"), help="folder of the runs and results.md"),
    preset: str = typer.Option("cpu", help="cpu, paper, or a preset TOML file"),
    grid: str = typer.Option(
        "main",
        help="main (teacher C, student D, baseline A), full (A–D × collab/solo + "
        "ablations) or paper (full + STG and AML, in the layout of the paper's Tables II–V)",
    ),
    epochs: int | None = typer.Option(None, help="override the preset's epochs"),
    workers: int | None = typer.Option(None, help="loader workers (override the preset)"),
    device: str = typer.Option("auto", help="auto, cpu, cuda"),
    stress: bool = typer.Option(
        False, help="also run `mmcd-model stress` on the runs; tables go into results.md"
    ),
    stress_stride: int = typer.Option(4, help="stress on every k-th test frame of each trial"),
    seeds: str = typer.Option(
        "0", help="comma-separated seeds, e.g. 0,1,2: one grid per seed and mean ± std"
    ),
    val_pin: Path | None = typer.Option(
        None, help="validation pin for every run (e.g. manifests/splits/builtin-seed0-val.json)"
    ),
) -> None:
    """Train and evaluate the paper's grid on DATASET; write results.md and results.json."""
    from mmcd_model.evaluation import reproduce as rp

    with one_line_errors():
        try:
            seed_list = tuple(int(s) for s in seeds.split(","))
        except ValueError:
            raise rp.UserError(f"--seeds must be comma-separated integers, not {seeds!r}") from None
        rp.run(
            rp.ReproduceConfig(
                data=str(data),
                out=str(out),
                preset=preset,
                grid=grid,
                epochs=epochs,
                workers=workers,
                device=device,
                stress=stress,
                stress_stride=stress_stride,
                seeds=seed_list,
                val_pin=str(val_pin) if val_pin else None,
            )
        )


# One docstring line: typer's command list shows its line breaks as they are.
def stress(
    ckpt: Path = typer.Option(..., help="checkpoint, e.g. runs/C/best.pt (the teacher)"),
    data: Path = typer.Option(
        ..., help="test split of the checkpoint's case, e.g. DATASET/cases/C/test"
    ),
    out: Path = typer.Option(
        ..., help="folder for stress.json, stress.md and one PNG per perturbation"
    ),
    student: Path | None = typer.Option(
        None, help="an RGB-only KD student: adds its rows and the switching policy"
    ),
    seed: int = typer.Option(0, help="seed of the perturbation draws"),
    perturbation: list[str] | None = typer.Option(
        None,
        help="lidar_failure, dropout, pose_translation, pose_yaw, latency, compression "
        "(repeatable; default all)",
    ),
    frame_stride: int = typer.Option(1, help="evaluate every k-th frame of each trial (faster)"),
    batch_size: int = typer.Option(16, help="frames per forward pass"),
    device: str = typer.Option("auto", help="auto, cpu, cuda"),
) -> None:
    """A checkpoint under LiDAR failure, dropout, pose noise, latency, compressed messages."""
    from mmcd_model.evaluation import perturb
    from mmcd_model.evaluation import stress as st

    with one_line_errors():
        names = tuple(perturbation) if perturbation else tuple(perturb.PERTURBATIONS)
        st.run(
            st.StressConfig(
                ckpt=str(ckpt),
                data=str(data),
                out=str(out),
                student=str(student) if student else None,
                seed=seed,
                perturbations=names,
                frame_stride=frame_stride,
                batch_size=batch_size,
                device=device,
            )
        )
