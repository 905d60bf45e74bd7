"""`mmcd-model fit` (docs/architecture.md §3.2): the epoch loop, the training order, validation
trials, presets, processes and the run log. Builds on `data` and `nets`; of `evaluation` it uses
only `metrics`, since the validation score is the evaluation's own score."""
