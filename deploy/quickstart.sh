#!/usr/bin/env bash
# The README's main job on the built-in default: set up, build, build the `quick` preset's four
# rooms (one per room type) into data/rooms, and train OMT on them with two local actors.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-2}"
bash deploy/setup.sh
cargo build --release --workspace --bins
# Incremental: rooms already built with the same settings are skipped.
./target/release/omt-sim build --scenes FloorPlan1,FloorPlan201,FloorPlan301,FloorPlan401 --out data/rooms
# config/quick.toml: preset quick (OMT with memory 4, the four rooms above, 150k frames).
./target/release/omt-learner train --config config/quick.toml --local-actors 2 "$@"
