"""`mmcd-data generate`: thin typer front end of mmcd_data.sim.generate."""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import typer

from cli.defaults import field_default, given
from cli.errors import UserError, one_line_errors


def generate(
    out: Path = typer.Option(Path("trials"), "--out", help="Folder for the trial MCAP files"),
    scenario: str = typer.Option(
        "all",
        "--scenario",
        help="all (the three ground scenarios), aerial, or a comma list of names",
    ),
    trials: int | None = typer.Option(
        None, "--trials", help="Trials per scenario (default: GenerateConfig's)"
    ),
    seed: int | None = typer.Option(
        None,
        "--seed",
        help="Base seed; the same seed gives identical files (default: GenerateConfig's)",
    ),
    workers: int = typer.Option(min(2, os.cpu_count() or 1), "--workers", help="Worker processes"),
    frames: int | None = typer.Option(
        None, "--frames", help="Frames per trial (default: GenerateConfig's)"
    ),
    rate: float | None = typer.Option(
        None, "--rate", help="Frame rate, Hz (default: GenerateConfig's)"
    ),
    background: int | None = typer.Option(
        None, "--background", help="Background vehicles per trial (default: GenerateConfig's)"
    ),
    image_size: str | None = typer.Option(
        None, "--image-size", help="Camera WIDTHxHEIGHT (default: CameraSpec's)"
    ),
    lidar_channels: int | None = typer.Option(
        None, "--lidar-channels", help="(default: GenerateConfig's LidarSpec)"
    ),
    lidar_azimuths: int | None = typer.Option(
        None,
        "--lidar-azimuths",
        help="Rays per channel (1024, the design's, "
        "takes ≈ 4× the disk; default: GenerateConfig's LidarSpec)",
    ),
    lidar_range: float | None = typer.Option(
        None, "--lidar-range", help="Maximum range, m (default: GenerateConfig's LidarSpec)"
    ),
    accident_share: float | None = typer.Option(
        None, "--accident-share", help="Share of accident-prone trials (default: GenerateConfig's)"
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
    engine: str | None = typer.Option(
        None,
        "--engine",
        help="local (worker processes) or ray (one Ray task per "
        "trial; default: GenerateConfig's, local)",
    ),
    ray_address: str | None = typer.Option(
        None,
        "--ray-address",
        help="with --engine ray: auto or ray://HOST:PORT "
        "joins a cluster (default: a local Ray instance of --workers CPUs)",
    ),
    depth: bool = typer.Option(
        False,
        "--depth/--no-depth",
        help="Also record each camera's 16-bit millimetre depth image "
        "(off: the files are as without the option)",
    ),
) -> None:
    """Record built-in scenario trials (RGB + LiDAR of every agent, expert brake) as MCAP files.

    Options left out take GenerateConfig's defaults (mmcd_data/sim/generate.py), read when the
    command runs: importing the generator loads Open3D, which `--help` should not wait for."""
    with one_line_errors():
        from mmcd_data.sim.generate import GenerateConfig, parse_scenarios, run

        lidar = field_default(GenerateConfig, "lidar")
        lidar = replace(
            lidar,
            **given(channels=lidar_channels, azimuths=lidar_azimuths, max_range_m=lidar_range),
        )
        camera = field_default(GenerateConfig, "camera")
        if image_size is not None:
            width, height = _size(image_size)
            camera = replace(camera, width=width, height=height)
        if lidar.channels < 1 or lidar.azimuths < 1 or lidar.max_range_m <= 0:
            raise UserError("LiDAR channels and azimuths must be at least 1 and the range positive")
        cfg = GenerateConfig(
            out=out,
            scenarios=parse_scenarios(scenario),
            workers=workers,
            lidar=lidar,
            camera=camera,
            progress=progress,
            depth=depth,
            **given(
                trials=trials,
                seed=seed,
                frames=frames,
                rate_hz=rate,
                background=background,
                accident_share=accident_share,
                engine=engine,
                ray_address=ray_address,
            ),
        )
        paths = run(cfg)
        print(f"wrote {len(paths)} trials to {out}")


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--image-size {text!r}: expected WIDTHxHEIGHT, e.g. 224x168") from None
    if w < 8 or h < 8:
        raise UserError(f"--image-size {text!r}: each side must be at least 8 pixels")
    return w, h
