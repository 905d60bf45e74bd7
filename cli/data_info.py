"""`mmcd-data info`: thin wrapper over mmcd_data.inspect.info."""

from __future__ import annotations

from cli.dataset_paths import dataset_argument


def info(dataset: str = dataset_argument("dataset to describe")) -> None:
    """Print a table of what the dataset holds: per scenario and per case."""
    from mmcd_data.inspect.info import InfoConfig, run

    run(InfoConfig(dataset=dataset))
