# Sourced by deploy/bench_e2e.sh and deploy/profile_update.sh.
# with_precision SRC PRECISION DST: DST is a copy of the config SRC with `learner.precision` set to
# PRECISION, the key added to its [learner] table (or a new table), so the preset and every other field
# stay as the file says.
with_precision() {
  local src=$1 precision=$2 dst=$3
  if grep -q '^\[learner\]' "$src"; then
    sed "s/^\[learner\]$/[learner]\nprecision = \"$precision\"/" "$src" >"$dst"
  else
    { cat "$src"; printf '\n[learner]\nprecision = "%s"\n' "$precision"; } >"$dst"
  fi
}
