"""`mmcd-data ingest`: thin wrapper over mmcd_data.ingest.dataset.run."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.command import progress_option
from cli.dataset_paths import dataset_option
from cli.defaults import declared
from cli.errors import UserError
from mmcd_data.io import progress as bars

# Read from their sources, so that `mmcd-data --help` does not load ingest (cv2, pyarrow, mcap).
INGEST = "mmcd_data.ingest.dataset"
FORMATS = declared("mmcd_data.sources.options", "FORMATS")  # what discovery tells apart


def _DEFAULT(name: str):  # noqa: N802 — reads like the literal it replaces
    return declared(INGEST, f"IngestConfig.{name}")


# One docstring line: typer's command list shows its line breaks as they are.
def ingest(
    src: list[Path] = typer.Argument(
        ..., help="MCAP trials, rosbag2 folders, ROS 2 .mcap files or COOPERNAUT folders"
    ),
    out: str = dataset_option(
        "dataset to write (created; rerunning into it resumes)", "DATASET", created=True
    ),
    fmt: str | None = typer.Option(
        _DEFAULT("fmt"),
        "--format",
        show_default="detected per source",
        help=f"force a source format: {', '.join(FORMATS)}",
    ),
    topic_map: Path | None = typer.Option(
        None, "--topic-map", help="TOML overriding the ROS 2 topic map, ego role, brake threshold"
    ),
    scenario: str | None = typer.Option(
        _DEFAULT("scenario"),
        "--scenario",
        show_default="the source's own, else unknown",
        help="scenario of every source of this call that --scenario-map does not name",
    ),
    scenario_map: Path | None = typer.Option(
        None,
        "--scenario-map",
        help="TOML whose [scenarios] table maps source paths (relative to it) to scenario names",
    ),
    workers: int = typer.Option(
        _DEFAULT("workers"), "--workers", min=1, help="processes for parallel trials"
    ),
    max_points: int = typer.Option(
        _DEFAULT("max_points"), "--max-points", help="LiDAR budget per scan; 0 keeps every point"
    ),
    comm_range: float = typer.Option(
        _DEFAULT("comm_range_m"),
        "--comm-range",
        help="collaborators beyond this many metres from the ego are dropped",
    ),
    brake_threshold: float = typer.Option(
        _DEFAULT("brake_threshold"), "--brake-threshold", help="brake_raw ≥ this → label 1"
    ),
    require: str = typer.Option(
        "",
        "--require",
        help="modalities every trial must have, else it is quarantined: "
        "'rgb,lidar' (the ego), 'cav1.lidar', 'all.rgb' (every agent)",
    ),
    samples_per_shard: int = typer.Option(
        _DEFAULT("samples_per_shard"), "--samples-per-shard", min=1
    ),
    min_shards: int = typer.Option(
        _DEFAULT("min_shards"),
        "--min-shards",
        min=1,
        help="per scenario, so every rank × worker gets a shard",
    ),
    progress: bool | None = progress_option(),
    engine: str = typer.Option(
        _DEFAULT("engine"),
        "--engine",
        help="stage 1 per source: local (worker processes) or ray (one Ray task per source)",
    ),
    ray_address: str | None = typer.Option(
        _DEFAULT("ray_address"),
        "--ray-address",
        show_default="a local Ray instance of --workers CPUs",
        help="with --engine ray: auto or ray://HOST:PORT joins a cluster",
    ),
) -> None:
    """Synchronise recorded trials into a dataset: trials/, shards/, manifest, quarantine, card."""
    if max_points < 0 or comm_range <= 0:
        raise UserError("--max-points must be ≥ 0 and --comm-range > 0")
    from mmcd_data.ingest.dataset import IngestConfig, run
    from mmcd_data.ingest.presence import parse_require

    if fmt is not None and fmt not in FORMATS:
        raise UserError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    cfg = IngestConfig(
        sources=tuple(str(p) for p in src),
        out=out,
        fmt=fmt,
        topic_map=str(topic_map) if topic_map else None,
        scenario=scenario,
        scenario_map=str(scenario_map) if scenario_map else None,
        workers=workers,
        max_points=max_points or None,
        comm_range_m=comm_range,
        brake_threshold=brake_threshold,
        require=parse_require(require),
        samples_per_shard=samples_per_shard,
        min_shards=min_shards,
        progress=bars.enabled(),  # the switch cli/command.py set from --progress/--no-progress
        engine=engine,
        ray_address=ray_address,
    )
    report = run(cfg)
    print(
        f"{out}: {len(report.trials)} trials "
        f"({len(report.built)} built, {len(report.skipped)} unchanged"
        + (f", {len(report.renamed)} renamed" if report.renamed else "")
        + "), "
        f"{report.samples} samples in {report.shards} shards, "
        f"{len(report.quarantine)} quarantine entries "
        f"({sum(q.get('severity') == 'note' for q in report.quarantine)} notes on kept trials)"
    )
