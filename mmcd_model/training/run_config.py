"""A run folder's `config.json` (docs/model.md §6): one declaration of its keys
(`mmcd_data.io.config_record`), written by `mmcd-model fit` (`mmcd_model.training.train`) and the
AML baseline's fit (`mmcd_model.families.aml`) with `RUN.write`, read by `reproduce` with
`RUN.read`. STG's run folder has none: its settings live in its checkpoint.
"""

from __future__ import annotations

from mmcd_data.io.config_record import ConfigKind, DictOf

_RUN_KEYS = {
    "fit": dict,  # the FitConfig as runs record it (mmcd_model.training.config.fit_record)
    "case": str,
    "model_config": dict,  # ModelConfig.to_dict()
    "steps_per_epoch": int,
    "train_samples": int,
    "slots": int,
    "brake_weight": (float, dict),  # one number, or one per scenario
}
RUN = ConfigKind(
    "run config",
    _RUN_KEYS
    | {
        "aux_active": dict,  # fit's auxiliary weights (auxiliary.AuxWeights); AML has none
        # the heads switched off for want of their targets → why; only when some are
        "aux_off": DictOf(str),
        "aml": dict,  # the AML baseline's rounds (mmcd_model.families.aml)
    },
    required=frozenset(_RUN_KEYS),
    # reproduce reads only the heads' keys, and a run folder written by hand may hold only them
    minimal=frozenset(),
)
