#!/usr/bin/env bash
# Table I at the medium budget: Random, Baseline and OMT-4 trained on the 80 training rooms
# with the `medium` preset (the quick preset's settings without dropout: gamma 0.9, lr 1e-4, the box-extent object grid; 3M frames, resumable
# on 2 cores), evaluated on the unseen eval rooms (22-26 of each type), written to docs/results/medium/.
# Its folder is runs/tables-medium-v2, apart from the dropout-0.1 table of runs/tables-medium: the
# harness refuses to put a run trained with another config (runs/tables-medium's OMT-4) into the table.
# Resumable: run it again after a stop and it continues the unfinished training run from its newest
# checkpoint (the tables harness skips finished runs and evaluations); room builds are incremental.
#
#   bash deploy/medium_table.sh            (SEEDS=0 EPISODES=50 METHODS=random,baseline,omt-4 by default)
#
# Needs the release binaries (cargo build --release --bins) and deploy/setup.sh's venv. BIN=dir runs
# the binaries of another folder (a copy of target/release, so that rebuilding does not change the
# omt-actor a resumed run restarts: its build key would no longer match the learner's).
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${BIN:-./target/release}
SEEDS=${SEEDS:-0}
EPISODES=${EPISODES:-50}
METHODS=${METHODS:-random,baseline,omt-4}
OUT=${OUT:-runs/tables-medium-v2}
for b in omt-sim omt-learner omt-actor; do
  [ -x "$bin/$b" ] || { echo "missing $bin/$b (fix: cargo build --release --bins, or BIN=<folder with the three binaries>)" >&2; exit 1; }
done
"$bin/omt-sim" build --scenes train --out data/rooms
"$bin/omt-sim" build --scenes eval --out data/rooms
# The 20 val rooms of the medium preset's evaluations during training (docs/evaluation.md).
"$bin/omt-sim" build --scenes val --out data/rooms
"$bin/omt-learner" tables --config config/medium.toml --methods "$METHODS" --seeds "$SEEDS" \
  --episodes "$EPISODES" --local-actors 2 --eval-workers 2 --out "$OUT"
mkdir -p docs/results/medium
cp "$OUT/tables.md" "$OUT/tables.json" docs/results/medium/
# Curves of every trained run, named by method and seed.
for run in "$OUT"/runs/*/; do
  name=$(basename "$run")
  "$bin/omt-learner" plot "$run" --out "docs/results/medium/curves_$name.png" --window 1000
done
echo "Table I (medium) in docs/results/medium/tables.md"
