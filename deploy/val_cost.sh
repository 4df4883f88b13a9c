#!/usr/bin/env bash
# The cost of evaluation during training: one quick-preset run trained in alternating segments of SECS
# seconds (default 180) with evaluation on and off (`eval.every_frames = 0`), each segment a `--resume`
# of the same run (`--allow-config-change` switches the arm), so both arms see the same policy, rooms
# and machine load. The "on" arm evaluates every EVERY frames (default 5000: the next evaluation is due
# before the last one ends, so one runs all the time, the most it can cost); the preset's cost is this
# slowdown times the share of the time an evaluation runs at its every_frames. Prints one row per
# segment (arm, frames, frames/s) and each evaluation's wall time from val.jsonl (docs/evaluation.md,
# "Evaluation during training"). Environment: SECS, SEGMENTS (default 6, first "on"), EVERY, DATASET
# (default data/rooms: the quick rooms and the val rooms), OUT (default /tmp/omt-val-cost; replaced).
# Usage: bash deploy/val_cost.sh
set -euo pipefail
cd "$(dirname "$0")/.."
SECS=${SECS:-180}
EVERY=${EVERY:-5000}
SEGMENTS=${SEGMENTS:-6}
DATASET=${DATASET:-data/rooms}
OUT=${OUT:-/tmp/omt-val-cost}
bin=target/release
rm -rf "$OUT" && mkdir -p "$OUT"
on="$OUT/on.toml"
off="$OUT/off.toml"
printf 'preset = "quick"\n[run]\ndir = "%s/runs"\n[env]\ndataset_dir = "%s"\n' "$OUT" "$DATASET" >"$on"
cp "$on" "$off"
printf '[eval]\nevery_frames = %s\n' "$EVERY" >>"$on"
printf '[eval]\nevery_frames = 0\n' >>"$off"
echo "| segment | arm | frames at its end | frames/s |"
echo "|---|---|---|---|"
for i in $(seq 1 "$SEGMENTS"); do
  if [ $((i % 2)) = 1 ]; then arm=on; else arm=off; fi
  extra=()
  [ "$i" -gt 1 ] && extra=(--resume --allow-config-change)
  RUST_LOG=info "$bin/omt-learner" train --config "$OUT/$arm.toml" --run-dir "$OUT/run" --local-actors 1 \
    --listen tcp/127.0.0.1:0 --max-seconds "$SECS" "${extra[@]}" >"$OUT/seg$i.json" 2>"$OUT/seg$i.log"
  python3 - "$OUT/seg$i.json" "$i" "$arm" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print(f"| {sys.argv[2]} | {sys.argv[3]} | {s['frames']} | {s['fps']:.0f} |")
PY
done
python3 - "$OUT/run/val.jsonl" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
for r in rows:
    print(f"evaluation {r['eval']}: {r['frames']} frames, SR {r['sr']}, SPL {r['spl']}, {r['episodes']} episodes in {r['elapsed_s']:.1f} s")
PY
