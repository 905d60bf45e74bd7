"""`mmcd-data generate`: thin typer front end of mmcd_data.sim.generate."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import typer

from cli.command import progress_option
from cli.defaults import declared, field_default
from cli.errors import UserError

GENERATE = "mmcd_data.sim.generate"  # read from its source: importing it loads Open3D


def _default(field: str):
    return declared(GENERATE, f"GenerateConfig.{field}")


def generate(
    out: Path = typer.Option(Path("trials"), "--out", help="Folder for the trial MCAP files"),
    scenario: str = typer.Option(
        "all",
        "--scenario",
        help="all (the three ground scenarios), aerial, or a comma list of names",
    ),
    trials: int = typer.Option(_default("trials"), "--trials", help="Trials per scenario"),
    seed: int = typer.Option(
        _default("seed"), "--seed", help="Base seed; the same seed gives identical files"
    ),
    workers: int = typer.Option(_default("workers"), "--workers", help="Worker processes"),
    frames: int = typer.Option(_default("frames"), "--frames", help="Frames per trial"),
    rate: float = typer.Option(_default("rate_hz"), "--rate", help="Frame rate, Hz"),
    background: int = typer.Option(
        _default("background"), "--background", help="Background vehicles per trial"
    ),
    image_size: str = typer.Option(
        f"{_default('camera.width')}x{_default('camera.height')}",
        "--image-size",
        help="Camera WIDTHxHEIGHT",
    ),
    lidar_channels: int = typer.Option(
        _default("lidar.channels"), "--lidar-channels", help="LiDAR channels (rows)"
    ),
    lidar_azimuths: int = typer.Option(
        _default("lidar.azimuths"),
        "--lidar-azimuths",
        help="Rays per channel (1024, the design's, takes ≈ 4× the disk)",
    ),
    lidar_range: float = typer.Option(
        _default("lidar.max_range_m"), "--lidar-range", help="Maximum range, m"
    ),
    accident_share: float = typer.Option(
        _default("accident_share"), "--accident-share", help="Share of accident-prone trials"
    ),
    progress: bool | None = progress_option(),
    engine: str = typer.Option(
        _default("engine"),
        "--engine",
        help="local (worker processes) or ray (one Ray task per trial)",
    ),
    ray_address: str | None = typer.Option(
        _default("ray_address"),
        "--ray-address",
        show_default="a local Ray instance of --workers CPUs",
        help="with --engine ray: auto or ray://HOST:PORT joins a cluster",
    ),
    depth: bool = typer.Option(
        _default("depth"),
        "--depth/--no-depth",
        help="Also record each camera's 16-bit millimetre depth image "
        "(off: the files are as without the option)",
    ),
) -> None:
    """Record built-in scenario trials (RGB + LiDAR of every agent, expert brake) as MCAP files."""
    # The defaults above are GenerateConfig's (mmcd_data/sim/generate.py), read from its source
    # by cli/defaults.py: importing the generator loads Open3D, which `--help` should not wait for.
    from mmcd_data.io import progress as bars
    from mmcd_data.sim.generate import GenerateConfig, parse_scenarios, run

    lidar, camera = sensor_specs(image_size, lidar_channels, lidar_azimuths, lidar_range)
    cfg = GenerateConfig(
        out=out,
        scenarios=parse_scenarios(scenario),
        trials=trials,
        seed=seed,
        workers=workers,
        frames=frames,
        rate_hz=rate,
        background=background,
        lidar=lidar,
        camera=camera,
        accident_share=accident_share,
        progress=bars.enabled(),
        depth=depth,
        engine=engine,
        ray_address=ray_address,
    )
    paths = run(cfg)
    print(f"wrote {len(paths)} trials to {out}")


def sensor_specs(
    image_size: str, lidar_channels: int, lidar_azimuths: int, lidar_range: float | None = None
):
    """The LiDAR and camera of `--image-size`, `--lidar-channels`, `--lidar-azimuths` and
    `--lidar-range` (None: generate's), over GenerateConfig's own specs (generate, drive)."""
    from mmcd_data.sim.generate import GenerateConfig

    lidar = field_default(GenerateConfig, "lidar")
    lidar = replace(
        lidar,
        channels=lidar_channels,
        azimuths=lidar_azimuths,
        max_range_m=lidar.max_range_m if lidar_range is None else lidar_range,
    )
    width, height = parse_image_size(image_size)
    camera = replace(field_default(GenerateConfig, "camera"), width=width, height=height)
    if lidar.channels < 1 or lidar.azimuths < 1 or lidar.max_range_m <= 0:
        raise UserError("LiDAR channels and azimuths must be at least 1 and the range positive")
    return lidar, camera


def parse_image_size(text: str) -> tuple[int, int]:
    """`--image-size WIDTHxHEIGHT` (generate, drive)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--image-size {text!r}: expected WIDTHxHEIGHT, e.g. 224x168") from None
    if w < 8 or h < 8:
        raise UserError(f"--image-size {text!r}: each side must be at least 8 pixels")
    return w, h
