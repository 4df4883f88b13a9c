#!/usr/bin/env bash
# The test command of the README and of CI: set up (idempotent), check formatting and clippy, build the
# binaries the integration tests start, and run every test of the workspace.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-2}"
step() { echo "== $* ($(date +%H:%M:%S))"; }

step "set-up"
bash deploy/setup.sh
step "rustfmt"
cargo fmt --all --check
step "clippy"
cargo clippy --release --workspace --all-targets -- -D warnings
step "build"
cargo build --release --workspace --bins
step "tests"
cargo test --release --workspace
step "all tests passed"
