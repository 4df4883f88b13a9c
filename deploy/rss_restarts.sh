#!/usr/bin/env bash
# Benchmark (docs/reliability.md): the learner's resident memory against actor restarts.
# A consume-only learner on the quick preset (it receives and counts rollouts and publishes weights
# versions, but does not train, so the CPU stays free) and one standalone actor that is killed with
# SIGKILL and started again every CYCLE_S seconds, CYCLES times; the learner's RSS is read after every
# cycle. Three arms in one run: omt's malloc settings (2 arenas, `omt_common::cli::limit_malloc_arenas`,
# and malloc_trim every 10 s, `trim_malloc_periodically`), 2 arenas without the trim, and glibc's default
# (MALLOC_ARENA_MAX = 8 per core) without it. Prints a table; OUT/<arm>.txt has the samples.
#
#   bash deploy/rss_restarts.sh [OUT]        (CYCLES=40 CYCLE_S=12 WARMUP=5; OUT defaults to runs/rss-restarts)
#
# Needs the release binaries (cargo build --release --bins) and the quick preset's four rooms in
# data/rooms (the README's main job builds them). About 3 x CYCLES x CYCLE_S seconds.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${BIN:-./target/release}
out=${1:-runs/rss-restarts}
CYCLES=${CYCLES:-40}
CYCLE_S=${CYCLE_S:-12}
WARMUP=${WARMUP:-5}
export LD_LIBRARY_PATH="${LD_LIBRARY_PATH:-$PWD/.venv/libtorch/lib}"
for b in omt-learner omt-actor; do
  [ -x "$bin/$b" ] || { echo "missing $bin/$b (fix: cargo build --release --bins)" >&2; exit 1; }
done
for room in FloorPlan1 FloorPlan201 FloorPlan301 FloorPlan401; do
  [ -e "data/rooms/$room.safetensors" ] || {
    echo "missing data/rooms/$room.safetensors (fix: $bin/omt-sim build --scenes FloorPlan1,FloorPlan201,FloorPlan301,FloorPlan401)" >&2
    exit 1
  }
done
mkdir -p "$out"
glibc_default=$((8 * $(nproc)))

rss() { awk '/VmRSS/{print $2}' "/proc/$1/status"; }

# arm NAME [ENV...]: one learner, CYCLES actor starts and kills; samples into $out/NAME.txt.
arm() {
  local name=$1; shift
  local dir="$out/$name" port=$((20000 + RANDOM % 20000))
  rm -rf "$dir"; mkdir -p "$dir"
  env "$@" "$bin/omt-learner" train --config config/quick.toml --run-dir "$dir/run" --consume-only \
    --listen "tcp/127.0.0.1:$port" --max-seconds $((CYCLES * CYCLE_S * 2 + 120)) > "$dir/learner.log" 2>&1 &
  local learner=$!
  sleep 5
  : > "$out/$name.txt"
  for i in $(seq 1 "$CYCLES"); do
    env "$@" "$bin/omt-actor" --config config/quick.toml --run-id run --connect "tcp/127.0.0.1:$port" \
      --actor-id 0 --incarnation "$i" > "$dir/actor.log" 2>&1 &
    local actor=$!
    sleep "$CYCLE_S"
    kill -9 "$actor"; wait "$actor" 2>/dev/null || true
    echo "$i $(rss "$learner")" >> "$out/$name.txt"
    printf '\r%s: restart %d/%d, learner RSS %d MiB ' "$name" "$i" "$CYCLES" $(($(rss "$learner") / 1024)) >&2
  done
  echo >&2
  kill -TERM "$learner"; wait "$learner" || true
}

arm omt-2-arenas-trim
arm 2-arenas-no-trim OMT_MALLOC_TRIM_S=0
arm glibc-default-no-trim MALLOC_ARENA_MAX="$glibc_default" OMT_MALLOC_TRIM_S=0

echo
echo "learner RSS over $CYCLES actor restarts (every $CYCLE_S s), after a warm-up of $WARMUP restarts:"
echo
echo "| malloc settings | RSS after warm-up (MiB) | RSS at the end (MiB) | growth | per restart (MiB) |"
echo "|---|---|---|---|---|"
for name in omt-2-arenas-trim 2-arenas-no-trim glibc-default-no-trim; do
  awk -v name="$name" -v w="$WARMUP" -v n="$CYCLES" -v g="$glibc_default" '
    $1 == w { a = $2 } $1 == n { b = $2 }
    END {
      if (name == "omt-2-arenas-trim") label = "2, malloc_trim every 10 s (omt)"
      else if (name == "2-arenas-no-trim") label = "2, no trim (OMT_MALLOC_TRIM_S=0)"
      else label = g " (glibc default, 8 per core), no trim"
      printf "| %s | %.1f | %.1f | %+.1f %% | %.2f |\n", label, a / 1024, b / 1024, 100 * (b - a) / a, (b - a) / 1024 / (n - w)
    }' "$out/$name.txt"
done
