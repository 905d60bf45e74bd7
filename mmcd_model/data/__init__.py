"""Case shards → the model's batch (docs/architecture.md §3.2): the case folder, the decoder, the
LiDAR input stage, the decoded cache, augmentation and the batch helpers. Builds on `nets` only."""
