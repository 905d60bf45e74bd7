"""`mmcd-model drive`: typer options → `DriveConfig` → `mmcd_model.evaluation.drive.run`.

Defaults are DriveConfig's, and for the trials' traffic and sensors `mmcd-data generate`'s
(GenerateConfig), read from their modules' sources by cli/defaults.py: importing either loads
Open3D (and a model policy torch), which `--help` should not wait for. `--workers` is processes,
as in generate (docs/cli.md §1).
"""

from __future__ import annotations

from pathlib import Path

import typer

from cli.command import progress_option
from cli.data_generate import sensor_specs
from cli.defaults import declared

DRIVE = "mmcd_model.evaluation.drive"
GENERATE = "mmcd_data.sim.generate"
NONE = "none"


def _default(field: str):
    return declared(DRIVE, f"DriveConfig.{field}")


def _generated(field: str):
    return declared(GENERATE, f"GenerateConfig.{field}")


# One docstring line: typer's command list shows its line breaks as they are.
def drive(
    out: Path = typer.Option(
        ..., help="folder for drive.json, drive.md, drive.png (and trials/ with --record)"
    ),
    policy: list[str] | None = typer.Option(
        None,
        "--policy",
        metavar="NAME",
        show_default=NONE,
        help="a reference policy: expert, never-brake or always-brake (repeatable)",
    ),
    ckpt: list[Path] | None = typer.Option(
        None,
        "--ckpt",
        show_default=NONE,
        help="a model policy: its checkpoint, e.g. runs/C/best.pt (repeatable)",
    ),
    scenario: list[str] = typer.Option(
        ["all"],
        "--scenario",
        help="all (the three ground scenarios), aerial, or names, comma-separated or repeated",
    ),
    trials: int = typer.Option(
        _default("trials"), help="episodes per scenario; the odd trials are accident-prone"
    ),
    seed: int = typer.Option(
        _default("seed"),
        help="seed of the episodes' trials (as generate's --seed); the built-in training "
        "set is seed 0, so the default gives scenes no model was fit on",
    ),
    latency_frames: int = typer.Option(
        _default("latency_frames"), help="apply every policy's decision k frames late"
    ),
    lidar_failure: str | None = typer.Option(
        None,
        metavar="AGENTS",
        show_default=NONE,
        help="model policies: whose LiDAR fails in the model's input: ego, collaborators or all",
    ),
    lidar_failure_from_s: float | None = typer.Option(
        None,
        metavar="SECONDS",
        show_default="from the start",
        help="with --lidar-failure: the episode time it fails from",
    ),
    lidar_failure_probability: float | None = typer.Option(
        None,
        metavar="P",
        show_default="always",
        help="with --lidar-failure: the chance it fails on a frame",
    ),
    fallback: Path | None = typer.Option(
        None, show_default=NONE, help="model policies: the checkpoint to fall back on"
    ),
    record: bool = typer.Option(
        _default("record"),
        "--record/--no-record",
        help="write every episode as a trial MCAP (the policy's brake as the action, the "
        "expert's beside it) under OUT/trials/POLICY/",
    ),
    device: str = typer.Option(_default("device"), help="auto, cpu, cuda (model policies)"),
    workers: int = typer.Option(_default("workers"), help="worker processes, one trial each"),
    background: int = typer.Option(_generated("background"), help="background vehicles per trial"),
    image_size: str = typer.Option(
        f"{_generated('camera.width')}x{_generated('camera.height')}",
        help="camera WIDTHxHEIGHT (what a model policy sees, and --record writes)",
    ),
    lidar_channels: int = typer.Option(_generated("lidar.channels"), help="LiDAR channels"),
    lidar_azimuths: int = typer.Option(_generated("lidar.azimuths"), help="rays per channel"),
    depth: bool = typer.Option(
        _default("depth"),
        "--depth/--no-depth",
        help="render every camera's depth image too (as generate --depth): what STG reads",
    ),
    progress: bool | None = progress_option(),
) -> None:
    """Closed loop: policies drive fresh simulator episodes; success, collision, timeout rates."""
    from mmcd_data.sim.generate import parse_scenarios
    from mmcd_model.evaluation import drive as dr

    lidar, camera = sensor_specs(image_size, lidar_channels, lidar_azimuths)
    scenarios: list[str] = []
    for text in scenario:
        scenarios += [s for s in parse_scenarios(text) if s not in scenarios]
    cfg = dr.DriveConfig(
        out=str(out),
        policies=tuple(policy or ()),
        ckpts=tuple(str(c) for c in ckpt or ()),
        scenarios=tuple(scenarios),
        trials=trials,
        seed=seed,
        latency_frames=latency_frames,
        lidar_failure=lidar_failure,
        lidar_failure_from_s=lidar_failure_from_s,
        lidar_failure_probability=lidar_failure_probability,
        fallback=str(fallback) if fallback else None,
        record=record,
        device=device,
        workers=workers,
        background=background,
        lidar=lidar,
        camera=camera,
        depth=depth,
    )
    dr.run(cfg)
