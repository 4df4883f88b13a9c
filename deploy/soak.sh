#!/usr/bin/env bash
# The soak (docs/reliability.md, "Soak"): one learner with 4 supervised local actors on the
# quick preset's four rooms for an hour, with the faults of tests/faults.rs at seeded random times
# (kill -9 of a local actor, kill -9 of the learner then --resume, bursts of hostile rollout payloads,
# forged weights and pause heartbeats). Prints the RSS, threads and open file descriptors of every
# process after its warm-up and at its end, the counters and the accounting identity of the final
# summary.json; writes them to OUT/soak.json and OUT/soak.png (OUT/soak.log is the printed output).
#
#   bash deploy/soak.sh [OUT]                      (OUT defaults to runs/soak; it must not hold a run yet)
#   SOAK_SECONDS=300 SOAK_WARMUP=60 bash deploy/soak.sh runs/soak-short
#
# Settings (environment): SOAK_SECONDS (3600), SOAK_WARMUP (180), SOAK_SAMPLE (30), SOAK_ACTORS (4),
# SOAK_SEED (1). It builds the release binaries it needs, and the four rooms into data/rooms if missing.
# The soak itself is the ignored test tests/soak.rs, so `cargo test` never runs it.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
out="${1:-runs/soak}"
mkdir -p "$out"
out="$(cd "$out" && pwd)"
export CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-2}"

cargo build --release -p omt-sim -p omt-learner -p omt-actor --bins
rooms="$root/data/rooms"
for room in FloorPlan1 FloorPlan201 FloorPlan301 FloorPlan401; do
  if [[ ! -e "$rooms/$room.safetensors" ]]; then
    ./target/release/omt-sim build --scenes FloorPlan1,FloorPlan201,FloorPlan301,FloorPlan401 --out "$rooms"
    break
  fi
done
cargo test --release -p omt-tests --test soak --no-run
echo "soak: ${SOAK_SECONDS:-3600} s, ${SOAK_ACTORS:-4} actors, into $out (log: $out/soak.log)"
SOAK_OUT="$out" SOAK_ROOMS="$rooms" \
  cargo test --release -p omt-tests --test soak -- --ignored --nocapture 2>&1 | tee "$out/soak.log"
