#!/usr/bin/env bash
# The test command of the README and of CI: set up (idempotent), test the Python driver scripts, check
# formatting and clippy, build the binaries the integration tests start, run every test of the
# workspace, then omt_torch's tests against the networks the Rust export test leaves behind.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-2}"
step() { echo "== $* ($(date +%H:%M:%S))"; }

# cargo gives rustc /dev/null as stdin when it probes the target; if something replaced the device
# with a plain file, that file's text is compiled and every build fails with "unknown start of token".
if [[ ! -c /dev/null ]]; then
  if [[ "$(id -u)" == 0 ]] && rm -f /dev/null && mknod -m 666 /dev/null c 1 3; then
    echo "omt test: /dev/null was a plain file (something renamed a file over it); restored the device" >&2
  else
    echo "omt test: /dev/null is not the null device (a plain file replaced it), so cargo cannot build." >&2
    echo "  Fix, as root: rm /dev/null && mknod -m 666 /dev/null c 1 3" >&2
    exit 1
  fi
fi

step "set-up"
bash deploy/setup.sh
step "driver scripts"
.venv/bin/python -m unittest discover -s deploy -p 'test_*.py'
step "rustfmt"
cargo fmt --all --check
step "clippy"
cargo clippy --release --workspace --all-targets -- -D warnings
step "build"
cargo build --release --workspace --bins
step "tests"
fixtures="$root/target/omt-torch-fixtures"
rm -rf "$fixtures"
OMT_TORCH_FIXTURES="$fixtures" cargo test --release --workspace
step "omt_torch tests"
OMT_TORCH_FIXTURES="$fixtures" .venv/bin/python -m pytest -q python/tests
step "all tests passed"
