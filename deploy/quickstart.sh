#!/usr/bin/env bash
# The README's main job on the built-in default: set up, build, build the `quick` preset's four rooms (one
# per room type), the unseen evaluation rooms (22-26 of each type) and the preset's four val rooms (21 of each type)
# into data/rooms, train OMT on the four rooms with one local actor of 8 environments, then evaluate the result and Random on the training rooms and on the unseen
# rooms and print SR and SPL side by side. Arguments go to `omt-learner train` (for example --resume or
# --max-seconds 300).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-2}"
bash deploy/setup.sh
cargo build --release --workspace --bins
bin=./target/release
quick_rooms=FloorPlan1,FloorPlan201,FloorPlan301,FloorPlan401
# Incremental: rooms already built with the same settings are skipped.
"$bin/omt-sim" build --scenes "$quick_rooms" --out data/rooms
"$bin/omt-sim" build --scenes eval --out data/rooms
# The quick preset's val rooms (21 of each type), for its evaluations during training (docs/evaluation.md).
"$bin/omt-sim" build --scenes FloorPlan21,FloorPlan221,FloorPlan321,FloorPlan421 --out data/rooms
# config/quick.toml: preset quick (OMT with memory 4, the four rooms above, S_bbox x5, progress reward 0.1, 550k frames) with one actor of 8 environments.
summary=$("$bin/omt-learner" train --config config/quick.toml --local-actors 1 "$@")
run_dir=$(printf '%s' "$summary" | .venv/bin/python -c 'import json, sys; print(json.load(sys.stdin)["run_dir"])')
echo "trained: $run_dir"
episodes=${OMT_EVAL_EPISODES:-20}
for scenes in "$quick_rooms" eval; do
  name=$([ "$scenes" = eval ] && echo unseen || echo train)
  "$bin/omt-learner" eval --checkpoint "$run_dir" --scenes "$scenes" --episodes "$episodes" --workers 2 \
    --out "$run_dir/eval-$name" >/dev/null
  "$bin/omt-learner" eval --model random --scenes "$scenes" --episodes "$episodes" --workers 2 \
    --out "$run_dir/eval-$name-random" >/dev/null
  # The ceiling: the full-knowledge optimum on the same starts under the run's rewards (under a second).
  "$bin/omt-learner" oracle --config "$run_dir/config.toml" --scenes "$scenes" --episodes "$episodes" \
    --out "$run_dir/oracle-$name" >/dev/null
done
.venv/bin/python - "$run_dir" "$episodes" <<'PY'
import json, sys
run, episodes = sys.argv[1:]
def overall(path):
    return json.load(open(f"{run}/{path}/summary.json"))["all"]["overall"]
def rate(path, ceiling=None):
    s = overall(path)
    share = f", {100 * s['sr'] / max(overall(ceiling)['sr'], 1e-9):.0f} % of the oracle's SR" if ceiling else ""
    return f"{s['sr']:6.2f} {s['spl']:6.2f}  ({s['episodes']} episodes{share})"
print(f"\nSR / SPL in %, {episodes} seeded episodes per (room, target), cap 300 (docs/evaluation.md):")
for name, label in [("train", "training rooms (FloorPlan1, 201, 301, 401)"), ("unseen", "unseen rooms 22-26 of each type")]:
    print(f"  {label}")
    print(f"    OMT-4 (this run)  {rate('eval-' + name, 'oracle-' + name)}")
    print(f"    Random            {rate('eval-' + name + '-random', 'oracle-' + name)}")
    print(f"    oracle (optimum)  {rate('oracle-' + name)}")
PY
