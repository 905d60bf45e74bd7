"""The networks (docs/architecture.md §3.2): trunks, the RGB and LiDAR models, the MMCD model and
its config, the distillation and auxiliary losses, the batch keys they read, and checkpoints on
disk.

Imports nothing from `data`, `training`, `evaluation` or `families`."""
