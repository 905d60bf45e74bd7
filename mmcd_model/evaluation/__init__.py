"""`mmcd-model eval`, `stress`, `drive` and `reproduce` (docs/architecture.md §3.2): the metrics,
the perturbations and message forms, closed-loop episodes, and the paper's grid and tables.
Builds on `data` and `nets` (and `training.distributed`, the processes both share); only
`reproduce`, which drives the grid, reaches the rest of `training` and `families`."""
