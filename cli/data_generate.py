"""`mmcd-data generate`: thin typer front end of mmcd_data.sim.generate."""

from __future__ import annotations

import os
from pathlib import Path

import typer

from cli.errors import one_line_errors


def generate(
    out: Path = typer.Option(Path("trials"), "--out", help="Folder for the trial MCAP files"),
    scenario: str = typer.Option("all", "--scenario",
                                 help="all (the three ground scenarios), aerial, or a comma list of names"),
    trials: int = typer.Option(24, "--trials", help="Trials per scenario"),
    seed: int = typer.Option(0, "--seed", help="Base seed; the same seed gives identical files"),
    workers: int = typer.Option(min(2, os.cpu_count() or 1), "--workers", help="Worker processes"),
    frames: int = typer.Option(60, "--frames", help="Frames per trial"),
    rate: float = typer.Option(10.0, "--rate", help="Frame rate, Hz"),
    background: int = typer.Option(30, "--background", help="Background vehicles per trial"),
    image_size: str = typer.Option("224x168", "--image-size", help="Camera WIDTHxHEIGHT"),
    lidar_channels: int = typer.Option(32, "--lidar-channels"),
    lidar_azimuths: int = typer.Option(256, "--lidar-azimuths", help="Rays per channel (1024, the design's, takes ≈ 4× the disk)"),
    lidar_range: float = typer.Option(100.0, "--lidar-range", help="Maximum range, m"),
    accident_share: float = typer.Option(0.5, "--accident-share", help="Share of accident-prone trials"),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
) -> None:
    """Record built-in scenario trials (RGB + LiDAR of every agent, expert brake) as MCAP files."""
    with one_line_errors():
        from mmcd_data.sim.generate import GenerateConfig, parse_scenarios, run
        from mmcd_data.sim.sensors import CameraSpec, LidarSpec

        width, height = _size(image_size)
        if lidar_channels < 1 or lidar_azimuths < 1 or lidar_range <= 0:
            raise ValueError("LiDAR channels and azimuths must be at least 1 and the range positive")
        cfg = GenerateConfig(
            out=out, scenarios=parse_scenarios(scenario), trials=trials, seed=seed, workers=workers,
            frames=frames, rate_hz=rate, background=background,
            lidar=LidarSpec(channels=lidar_channels, azimuths=lidar_azimuths, max_range_m=lidar_range),
            camera=CameraSpec(width=width, height=height), accident_share=accident_share, progress=progress,
        )
        paths = run(cfg)
        print(f"wrote {len(paths)} trials to {out}")


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--image-size {text!r}: expected WIDTHxHEIGHT, e.g. 224x168") from None
    if w < 8 or h < 8:
        raise ValueError(f"--image-size {text!r}: each side must be at least 8 pixels")
    return w, h
