#!/usr/bin/env bash
# The main job on the built-in data, from a fresh machine: set up, generate the default set
# (3 ground scenarios × 24 trials), look at one trial, ingest, split into the paper's cases,
# train the Case C teacher, the Case D KD student, the Case A baseline and the
# non-collaborative C-solo, evaluate each on its test split, let each drive 8 fresh episodes per
# scenario in the closed loop beside the reference policies, and print the tables. Outputs: data/
# (trials, dataset) and runs/.
# Rerunning reuses finished steps (generation and training are skipped when their outputs exist).
set -euo pipefail
cd "$(dirname "$0")/.."
MMCD_EXTRAS="" bash scripts/setup.sh  # the package alone: the test extras are for the suite
# shellcheck disable=SC1091
source .venv/bin/activate

SEED=${SEED:-0}
WORKERS=${WORKERS:-2}
RAW=data/generated
DATASET=data/dataset
RUNS=runs/cpu

step() { printf '\n== %s\n' "$*"; }

step "generate: 3 ground scenarios × 24 trials (seed $SEED)"
if [[ ! -f $RAW/.complete-$SEED ]]; then
  mmcd-data generate --scenario all --trials 24 --seed "$SEED" --workers "$WORKERS" --out "$RAW"
  touch "$RAW/.complete-$SEED"
fi
mmcd-data show "$RAW/overtaking-0000.mcap" --out "$RUNS/contact_sheet_overtaking-0000.png"

step "ingest → $DATASET"
mmcd-data ingest "$RAW" --out "$DATASET" --workers "$WORKERS"

step "split: Cases A, C, D (collaborative) and C-solo, 12 train / 12 test trials per scenario; probe of case C"
# Building case C also runs the learnability probe (mmcd-data probe): cases/C/probe.json and the
# "## Probe" section of the dataset cards.
# The built-in set of seed 0 has its split pinned in the repository: a changed generator that
# changes which trials brake makes this step fail loudly instead of re-splitting silently.
PIN=()
[[ $SEED == 0 ]] && PIN=(--pin manifests/splits/builtin-seed0.json)
mmcd-data split "$DATASET" --case A --case C --case D "${PIN[@]}"
mmcd-data split "$DATASET" --case C --solo "${PIN[@]}"
# `mmcd-data verify "$DATASET"` re-hashes every file against the manifest (≈ 1 min): the check
# for a dataset that was copied or stored; a freshly ingested one was checked as it was written.
mmcd-data info "$DATASET"

step "train and evaluate: teacher (C), KD student (D), baseline (A), C-solo; cpu preset; closed loop"
# The validation trials (2 of the 12 train trials per scenario) of seed 0 are pinned too.
VAL=()
[[ $SEED == 0 && -f manifests/splits/builtin-seed0-val.json ]] && VAL=(--val-pin manifests/splits/builtin-seed0-val.json)
# Then every model drives 8 fresh episodes per scenario (seed 1000, half accident-prone) beside
# the expert, never-brake and always-brake: runs/cpu/drive/ and results.md's "Closed loop".
mmcd-model reproduce --data "$DATASET" --out "$RUNS" --preset cpu --grid main "${VAL[@]}" \
  --drive-trials 8 --drive-workers "$WORKERS"
