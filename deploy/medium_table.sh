#!/usr/bin/env bash
# The medium-budget campaign of Tables I and II: every (method, seed) job trained on the 80 training
# rooms with the `medium` preset (config/medium.toml, frozen for the whole campaign), evaluated on the 20
# unseen eval rooms (22-26 of each type), one job after another in the order of JOBS, each finished
# job's results committed to git at once (docs/results/medium/evals/<job>/ and runs/<job>/), so that a lost
# machine costs only the job in progress.
#
#   bash deploy/medium_table.sh                 (the Table I jobs, binaries frozen into runs/campaign-bin)
#   TABLE=2 bash deploy/medium_table.sh         (the Table II jobs: the five ablations at memory 4)
#   JOBS="omt-4:0 baseline:1" bash deploy/medium_table.sh
#
# Resumable: run the same command again after a stop; finished jobs are skipped (the tables harness
# keeps their evaluations), the unfinished training run resumes from its newest checkpoint, room builds
# are incremental. One set of binaries serves a whole table: BIN (default runs/campaign-bin-t<TABLE>)
# is filled once from target/release and never rebuilt, so rebuilding the workspace meanwhile changes
# nothing a resumed run starts (a resumed actor must have the learner's build key). Its COMMIT file names
# the commit the binaries were built from; on a new machine, build that commit (git worktree add
# ../omt-bin <commit> && cd ../omt-bin && cargo build --release --bins) and pass BIN=../omt-bin/target/release.
#
# COMMIT=0 skips the git commits (the results stay in runs/). Needs deploy/setup.sh's venv.
set -euo pipefail
cd "$(dirname "$0")/.."
TABLE=${TABLE:-1}
# The jobs of each table in the order they run: OMT-4 and the Baseline with 3 seeds, first the two
# arms of the paper's central comparison; SP last (its learner is the slowest per frame). A
# `world1:<method>:<seed>` job evaluates a finished job's checkpoint (Random: the untrained policy) on
# the eval rooms of a second world, `omt-sim build --seed 1` (never trained or tuned on), into
# docs/results/medium/world1/.
T1_JOBS="random:0 omt-4:0 baseline:0 world1:random:0 world1:omt-4:0 world1:baseline:0 omt-4:1 baseline:1 baseline-lstm:0 omt-32:0 omt-16:0 omt-4:2 baseline:2 sp:0"
T2_JOBS="omt-no-object-memory-4:0 omt-no-scene-memory-4:0 omt-no-scene-4:0 omt-no-temporal-encoding-4:0 omt-no-transformer-4:0"
case "$TABLE" in
  1) default_jobs=$T1_JOBS ;;
  2) default_jobs=$T2_JOBS ;;
  *) echo "TABLE=$TABLE: use 1 (Table I) or 2 (Table II)" >&2; exit 2 ;;
esac
JOBS=${JOBS:-$default_jobs}
EPISODES=${EPISODES:-50}
OUT=${OUT:-runs/campaign-medium}
BIN=${BIN:-runs/campaign-bin-t$TABLE}
COMMIT=${COMMIT:-1}
RESULTS=docs/results/medium
# Both tables' jobs: the report's rows and status (pending ones included).
ALL_JOBS=$(echo $T1_JOBS $T2_JOBS | tr ' ' '\n' | grep -v '^world1:' | tr '\n' ',' | sed 's/,$//')
WORLD1=data/rooms-world1

# The binaries this table's finished jobs ran on, if any: a new set would mix two in one table.
recorded=""
for job in $JOBS; do
  j=${job#world1:}
  f="$RESULTS/evals/${j%%:*}__s${j##*:}/BINARIES_COMMIT"
  if [ -f "$f" ]; then recorded=$(cat "$f"); break; fi
done
if [ ! -f "$BIN/COMMIT" ] && [ -n "$recorded" ] && [ "$recorded" != "$(git rev-parse HEAD)" ]; then
  echo "this table's finished jobs ran on the binaries of $recorded, and $BIN holds none: build that commit" >&2
  echo "(git worktree add ../omt-bin $recorded && (cd ../omt-bin && cargo build --release --bins) &&" >&2
  echo " mkdir -p $BIN && cp ../omt-bin/target/release/omt-{sim,learner,actor} $BIN/ && echo $recorded > $BIN/COMMIT)" >&2
  exit 1
fi
if [ ! -f "$BIN/COMMIT" ]; then
  # Freeze the binaries of a clean tree, so that the recorded commit is what they were built from.
  if [ -n "$(git status --porcelain --untracked-files=no -- common sim actor learner Cargo.toml Cargo.lock config)" ]; then
    echo "the tree has uncommitted changes in code or config: commit them first, or pass BIN=<folder with the binaries and a COMMIT file>" >&2
    exit 1
  fi
  cargo build --release --bins
  mkdir -p "$BIN"
  cp -a target/release/omt-sim target/release/omt-learner target/release/omt-actor "$BIN/"
  git rev-parse HEAD > "$BIN/COMMIT"
fi
for b in omt-sim omt-learner omt-actor; do
  [ -x "$BIN/$b" ] || { echo "missing $BIN/$b (fix: BIN=<folder with the three binaries of commit $(cat "$BIN/COMMIT")>)" >&2; exit 1; }
done
bin_commit=$(cat "$BIN/COMMIT")

"$BIN/omt-sim" build --scenes train --out data/rooms
"$BIN/omt-sim" build --scenes eval --out data/rooms
# The 20 val rooms of the medium preset's evaluations during training (docs/evaluation.md).
"$BIN/omt-sim" build --scenes val --out data/rooms

# Copies one finished job's record into the repository, in the harness's own layout (so that
# `omt-learner tables --report --out docs/results/medium` reads it as it reads $OUT), and commits it
# (only those paths).
publish() {
  local name=$1 eval_dest="$RESULTS/evals/$1" run_dest="$RESULTS/runs/$1"
  mkdir -p "$eval_dest"
  cp "$OUT/evals/$name/summary.json" "$OUT/evals/$name/summary.md" "$eval_dest/"
  gzip -9 -n -c "$OUT/evals/$name/episodes.jsonl" > "$eval_dest/episodes.jsonl.gz"
  echo "$bin_commit" > "$eval_dest/BINARIES_COMMIT"
  local paths=("$eval_dest")
  if [ -d "$OUT/runs/$name" ]; then
    mkdir -p "$run_dest"
    cp "$OUT/runs/$name/config.toml" "$OUT/runs/$name/summary.json" "$run_dest/"
    [ -f "$OUT/runs/$name/val.jsonl" ] && cp "$OUT/runs/$name/val.jsonl" "$run_dest/"
    "$BIN/omt-learner" plot "$OUT/runs/$name" --out "$run_dest/curves.png" --window 1000 || echo "no curves for $name" >&2
    paths+=("$run_dest")
  fi
  if [ ! -f "$RESULTS/evals/oracle/summary.json" ] && [ -f "$OUT/evals/oracle/summary.json" ]; then
    mkdir -p "$RESULTS/evals/oracle"
    cp "$OUT/evals/oracle/summary.json" "$OUT/evals/oracle/summary.md" "$RESULTS/evals/oracle/"
    paths+=("$RESULTS/evals/oracle")
  fi
  # The tables, paired differences, curves and status of everything committed so far, where the
  # binaries in REPORT_BIN (default: target/release) have `tables --report`.
  local report_bin=${REPORT_BIN:-target/release/omt-learner}
  if "$report_bin" tables --help 2>/dev/null | grep -q -- '--report'; then
    if "$report_bin" tables --report --config config/medium.toml --jobs "$ALL_JOBS" --seeds 0 \
      --episodes "$EPISODES" --out "$RESULTS" --title "Tables I and II at the medium budget" \
      --resume "bash deploy/medium_table.sh (TABLE=2 for Table II)" > /dev/null; then
      paths+=("$RESULTS/README.md" "$RESULTS/tables.md" "$RESULTS/tables.json" "$RESULTS/val_curves.png")
      [ -f "$RESULTS/tables.png" ] && paths+=("$RESULTS/tables.png")
    fi
  fi
  if [ "$COMMIT" = 1 ]; then
    git add -- "${paths[@]}" || true
    local tries=0
    until git commit -q -m "Medium campaign (table $TABLE): $name evaluated on the eval rooms (binaries of $bin_commit)" -- "${paths[@]}"; do
      tries=$((tries + 1))
      [ $tries -lt 10 ] || { echo "could not commit ${paths[*]} (the results stay there and in $OUT)" >&2; return 0; }
      sleep 5
    done
  fi
}

# Evaluates job $2 (a finished one; Random untrained) on the second world's eval rooms and commits it.
world1() {
  local method=$1 name=$2 dest="$RESULTS/world1/evals/$2"
  "$BIN/omt-sim" build --scenes eval --seed 1 --out "$WORLD1"
  local source=(--checkpoint "$OUT/runs/$name")
  [ "$method" = random ] && source=(--model random --config config/medium.toml)
  "$BIN/omt-learner" eval "${source[@]}" --label "$method" --dataset "$WORLD1" --scenes eval \
    --episodes "$EPISODES" --seed 0 --workers 2 --out "$OUT/world1/evals/$name" > /dev/null
  mkdir -p "$dest"
  cp "$OUT/world1/evals/$name/summary.json" "$OUT/world1/evals/$name/summary.md" "$dest/"
  gzip -9 -n -c "$OUT/world1/evals/$name/episodes.jsonl" > "$dest/episodes.jsonl.gz"
  echo "$bin_commit" > "$dest/BINARIES_COMMIT"
  if [ "$COMMIT" = 1 ]; then
    git add -- "$dest" || true
    git commit -q -m "Medium campaign: $name evaluated on the second world's eval rooms (omt-sim build --seed 1; binaries of $bin_commit)" -- "$dest" || echo "could not commit $dest" >&2
  fi
}

for job in $JOBS; do
  if [ "${job%%:*}" = world1 ]; then
    rest=${job#world1:}
    name="${rest%%:*}__s${rest##*:}"
    if [ -f "$RESULTS/world1/evals/$name/summary.json" ]; then
      echo "== world1 $name: committed before, skipped"
    else
      echo "== world1 $name ($(date -u +%H:%M:%S) UTC)"
      world1 "${rest%%:*}" "$name"
    fi
    continue
  fi
  method=${job%%:*}
  seed=${job##*:}
  name="${method}__s${seed}"
  if [ -f "$RESULTS/evals/$name/summary.json" ]; then
    echo "== $name: committed before, skipped"
    continue
  fi
  echo "== $name ($(date -u +%H:%M:%S) UTC)"
  "$BIN/omt-learner" tables --config config/medium.toml --methods "$method" --seeds "$seed" \
    --episodes "$EPISODES" --local-actors 2 --eval-workers 2 --out "$OUT" > /dev/null
  publish "$name"
  echo "== $name done ($(date -u +%H:%M:%S) UTC)"
done
echo "campaign (table $TABLE) finished: $JOBS"
