"""mmcd_data: generate, ingest, curate and split multi-vehicle RGB + LiDAR trials."""

__version__ = "0.1.0"
