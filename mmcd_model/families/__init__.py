"""The model families (docs/model.md §10): `dispatch`, the one place a run's family picks its
procedure, and the baselines' own procedures, `aml` and `stg_run` (over `stg`), built on
`training` and `evaluation`."""
