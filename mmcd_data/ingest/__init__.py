"""`mmcd-data ingest` (docs/architecture.md §4): stage 1 per source, in worker processes
(`per_source`), stage 2 the dataset (`dataset`), and which modalities a recording lacks
(`presence`)."""
