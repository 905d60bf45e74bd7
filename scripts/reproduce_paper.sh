#!/usr/bin/env bash
# The paper's Tables II–V on the built-in data, from a fresh machine (a long job, not the main job
# and not in CI): set up; generate the ground set (3 scenarios) and the aerial-ground set (the
# 3 aerial_* scenarios, one ground and one UAV collaborator), both with depth images for STG;
# ingest; split each into all eight cases; run `reproduce --grid paper` on each, once per seed.
#
#   bash scripts/reproduce_paper.sh [SEEDS]      # SEEDS: comma list, default 0 (e.g. 0,1,2)
#
# Resumable: a generated set is kept once complete, ingest skips trials already in the dataset,
# split reuses its pin, and reproduce reuses every finished run (training resumes from last.pt).
# Each step and each run prints one progress line (`== ...`); the full output is in
# runs/paper/NAME/reproduce.log. Outputs: data/paper/ and
# runs/paper/{ground,aerial}/ (results.md, results.json, results.png).
#
# Splits: the ground set of data seed 0 is the main job's set plus depth, whose trials and
# braking are the same, so it reuses the committed pin manifests/splits/builtin-seed0.json. The
# aerial set's pin is written on its first split to manifests/splits/builtin-aerial-seed0.json
# (`mmcd-data split --pin` writes a pin that does not exist yet, and checks it on every later
# run); commit it to pin the aerial split as the ground one is.
set -euo pipefail
cd "$(dirname "$0")/.."
SEEDS=${1:-0}
MMCD_EXTRAS="" bash scripts/setup.sh  # the package alone: the test extras are for the suite
# shellcheck disable=SC1091
source .venv/bin/activate

DATA_SEED=${DATA_SEED:-0}
WORKERS=${WORKERS:-2}
TRIALS=${TRIALS:-24}
PRESET=${PRESET:-cpu}
ROOT=data/paper
RUNS=runs/paper

step() { printf '== %s\n' "$*"; }

one_set() {  # one_set NAME SCENARIOS PIN
  local name=$1 scenarios=$2 pin=$3
  local raw=$ROOT/$name-generated dataset=$ROOT/$name
  if [[ ! -f $raw/.complete-$DATA_SEED ]]; then
    step "$name: generate $scenarios × $TRIALS trials with depth (seed $DATA_SEED)"
    mmcd-data generate --scenario "$scenarios" --trials "$TRIALS" --seed "$DATA_SEED" --depth \
      --workers "$WORKERS" --out "$raw"
    touch "$raw/.complete-$DATA_SEED"
  fi
  step "$name: generated ($raw)"
  mmcd-data ingest "$raw" --out "$dataset" --workers "$WORKERS"
  step "$name: ingested ($dataset)"
  local pin_args=()
  [[ -n $pin ]] && pin_args=(--pin "$pin")
  mmcd-data split "$dataset" --all "${pin_args[@]}"
  step "$name: split into cases A–D, collaborative and solo"
  local val=()
  [[ $name == ground && $DATA_SEED == 0 && -f manifests/splits/builtin-seed0-val.json ]] &&
    val=(--val-pin manifests/splits/builtin-seed0-val.json)
  mkdir -p "$RUNS/$name"
  # the full output goes to the log; the terminal gets reproduce's one line per run (`== NAME: ...`)
  mmcd-model reproduce --data "$dataset" --out "$RUNS/$name" --preset "$PRESET" --grid paper \
    --seeds "$SEEDS" "${val[@]}" 2>&1 | tee -a "$RUNS/$name/reproduce.log" | grep --line-buffered '^== '
  step "$name: tables in $RUNS/$name/results.md, figure in $RUNS/$name/results.png"
}

GROUND_PIN="" AERIAL_PIN=""
if [[ $DATA_SEED == 0 && $TRIALS == 24 ]]; then
  GROUND_PIN=manifests/splits/builtin-seed0.json
  AERIAL_PIN=manifests/splits/builtin-aerial-seed0.json
fi
one_set ground all "$GROUND_PIN"
one_set aerial aerial "$AERIAL_PIN"
step "done: seeds $SEEDS"
