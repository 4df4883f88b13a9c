#!/usr/bin/env bash
# The README's main job. It grows with the project: today it sets up, builds the binaries and runs
# the most useful thing that exists (see README "What the main job does today").
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-2}"
bash deploy/setup.sh
cargo build --release --workspace --bins
./target/release/omt-sim objects
