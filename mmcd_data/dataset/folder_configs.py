"""The `config.json` of each folder the data commands write, one declaration per kind
(`mmcd_data.io.config_record`): its writer is `KIND.write`, its reader `KIND.read`.

- `GENERATED`: a folder of generated trials (`mmcd-data generate`); no command reads it back.
- `DATASET`: a dataset (`mmcd-data ingest`); `split` reads the shard layout from it.
- `CASE`: a case folder (`mmcd-data split`, docs/data-contract.md §4.1); `verify` reads the split
  it records, the trainer the case (`mmcd_model.data.case_folder`). A case folder made by hand
  may name its case and nothing more.

The keys are the commands' settings as they save them: an option that is off or left at its
default is left out where its writer says so (`optional` below), so that the config of a
default run stays as it was.
"""

from __future__ import annotations

from mmcd_data.io.config_record import ConfigKind, DictOf

_MAYBE_STR = (str, type(None))

# --- mmcd-data generate (mmcd_data.sim.generate) ----------------------------------------------
_GENERATED_KEYS = {
    "command": str,
    "out": str,
    "scenarios": list,
    "trials": int,
    "seed": int,
    "workers": int,
    "frames": int,
    "rate_hz": float,
    "background": int,
    "lidar": dict,  # LidarSpec, as dataclasses.asdict gives it
    "camera": dict,  # CameraSpec, likewise
    "accident_share": float,
    "accident": (bool, type(None)),
    "progress": bool,
}
_GENERATED_OPTIONAL = {"depth": bool, "engine": str, "ray_address": _MAYBE_STR}
GENERATED = ConfigKind(
    "generated set config",
    _GENERATED_KEYS | _GENERATED_OPTIONAL,
    required=frozenset(_GENERATED_KEYS),
)

# --- mmcd-data ingest (mmcd_data.ingest.dataset) ----------------------------------------------
_INGEST_KEYS = {
    "sources": list,
    "out": str,
    "fmt": _MAYBE_STR,
    "topic_map": _MAYBE_STR,
    "workers": int,
    "max_points": (int, type(None)),
    "comm_range_m": float,
    "brake_threshold": float,
    "tolerance_s": (float, type(None)),
    "require": list,
    "samples_per_shard": int,
    "min_shards": int,
    "progress": bool,
}
_INGEST_OPTIONAL = {
    "engine": str,
    "ray_address": _MAYBE_STR,
    "scenario": str,
    "scenario_map": str,
}
INGEST_SETTINGS = ConfigKind(
    "ingest settings", _INGEST_KEYS | _INGEST_OPTIONAL, required=frozenset(_INGEST_KEYS)
)
SYNC_SETTINGS = ConfigKind(
    "sync settings",
    {
        "comm_range_m": float,
        "tolerance_s": (float, type(None)),
        "max_points": (int, type(None)),
        "brake_threshold": float,
    },
    required=frozenset({"comm_range_m", "tolerance_s", "max_points", "brake_threshold"}),
)
_DATASET_KEYS = {
    "command": str,
    "version": str,
    "config": INGEST_SETTINGS,
    "sync": SYNC_SETTINGS,
    "samples_per_shard_by_scenario": DictOf(int),
}
DATASET = ConfigKind("dataset config", _DATASET_KEYS, required=frozenset(_DATASET_KEYS))

# --- mmcd-data split (mmcd_data.split.cases) --------------------------------------------------
_SCENARIO_SIDES = ConfigKind(
    "a scenario's trials",
    {"train": list, "test": list},
    required=frozenset({"train", "test"}),
    minimal=frozenset(),
)
SPLIT_RECORD = ConfigKind(
    "split record",
    {
        "seed": int,
        "train": (int, type(None)),  # None: the split was by share (`test_share`)
        "test": (int, type(None)),
        "scenarios": DictOf(_SCENARIO_SIDES),
    },
    required=frozenset({"seed", "train", "test", "scenarios"}),
    minimal=frozenset({"scenarios"}),
)
_CASE_KEYS = {
    "case": str,  # the case folder's name: `D`, `D-solo` (schema.Case.folder)
    "name": str,
    "solo": bool,
    "modalities": DictOf(list),  # split → the modalities the case keeps
    "samples_per_shard": int,
    "min_shards": int,
    "split": SPLIT_RECORD,
}
CASE = ConfigKind(
    "case folder config",
    _CASE_KEYS | {"command": dict},  # the split command's record, when it has one
    required=frozenset(_CASE_KEYS),
    minimal=frozenset({"case"}),
)
