#!/usr/bin/env bash
# Scale by simulation on one machine (docs/cluster.md, "Scale"): one consume-only learner (it receives,
# decodes, validates, queues and counts rollouts and publishes weights versions, but does not train) and
# N simulated actors (`omt-actor --simulate-rate --simulate-actors N`: one process, a thread and a Zenoh
# session per actor) on TCP loopback: real
# environments, rollouts, heartbeats, pauses and weights, uniform random actions instead of the model's.
# Two modes:
#   ingest - N in ACTORS (default "1 8 64"), each asking for RATE rollouts/s (default 1000, more than
#            the learner takes: its flow control paces the actors): the learner's ingest limit.
#   local  - N in ACTORS (default "1 4 16") at RATE rollouts/s each (default 5, so that ingest costs
#            little): what the weight copies to N local actors over TCP loopback cost the learner.
# Each row waits until the learner has heard all N actors, then WARM seconds (default 10), then measures
# a window of SECS seconds (default 40) between two lines of the learner's updates.jsonl: rollouts and
# frames accepted per second, weights versions published, the learner's CPU (utime + stime from
# /proc) per second and per 1,000 rollouts, the actors' CPU, the load average. Prints a markdown table;
# OUT/<mode>-<N>/ holds each row's run folder and logs.
#
#   bash deploy/bench_scale.sh ingest|local [config]      (default config/quick.toml)
#
# Environment: ACTORS, RATE, SECS, WARM, OUT (default /tmp/omt-scale), BIN (the folder of the binaries,
# default target/release). Needs the release binaries
# (cargo build --release --workspace --bins) and the config's rooms (env.dataset_dir).
set -euo pipefail
cd "$(dirname "$0")/.."
mode=${1:-}
CONFIG=${2:-config/quick.toml}
case "$mode" in
  ingest) ACTORS=${ACTORS:-"1 8 64"}; RATE=${RATE:-1000} ;;
  local) ACTORS=${ACTORS:-"1 4 16"}; RATE=${RATE:-5} ;;
  *) echo "usage: bash deploy/bench_scale.sh ingest|local [config] (got mode '$mode')" >&2; exit 1 ;;
esac
SECS=${SECS:-40}
WARM=${WARM:-10}
OUT=${OUT:-/tmp/omt-scale}
BIN=${BIN:-target/release}
for v in SECS WARM; do
  [[ "${!v}" =~ ^[0-9]+$ ]] || { echo "$v must be a whole number of seconds, not '${!v}'" >&2; exit 1; }
done
for b in omt-learner omt-actor; do
  [ -x "$BIN/$b" ] || { echo "missing $BIN/$b (fix: cargo build --release --workspace --bins)" >&2; exit 1; }
done
[ -f "$CONFIG" ] || { echo "no config $CONFIG (fix: pass an existing config file)" >&2; exit 1; }
mkdir -p "$OUT"
tick=$(getconf CLK_TCK)
source deploy/learner_port.sh

# cpu PID...: the summed utime + stime of the processes, in clock ticks (0 for one already gone).
cpu() {
  local total=0 p
  for p in "$@"; do
    total=$((total + $(awk '{print $14 + $15}' "/proc/$p/stat" 2>/dev/null || echo 0)))
  done
  echo "$total"
}

# sample DIR LEARNER ACTORS...: one line of JSON: the learner's last updates.jsonl line, its CPU and the
# actors' CPU (ticks), the wall clock.
sample() {
  local dir=$1 learner=$2; shift 2
  printf '{"line": %s, "learner_ticks": %s, "actor_ticks": %s, "wall": %s}\n' \
    "$(tail -n 1 "$dir/updates.jsonl")" "$(cpu "$learner")" "$(cpu "$@")" "$(date +%s.%N)"
}

echo "| mode | actors | rate asked per actor | rollouts/s | frames/s | versions/s | learner CPU | learner CPU-s per 1000 rollouts | actors' CPU | load |"
echo "|---|---|---|---|---|---|---|---|---|---|"
for n in $ACTORS; do
  run="$mode-$n"
  dir="$OUT/$run"
  rm -rf "$dir" "$OUT/$run".*.log
  RUST_LOG=info "$BIN/omt-learner" train --config "$CONFIG" --run-dir "$dir" --consume-only \
    --listen tcp/127.0.0.1:0 --threads 1 --max-seconds $((SECS + WARM + 600)) \
    >"$OUT/$run.learner.out" 2>"$OUT/$run.learner.log" &
  learner=$!
  port=$(learner_port "$OUT/$run.learner.log")
  [ -n "$port" ] || { echo "the learner did not start; see $OUT/$run.learner.log" >&2; kill "$learner"; exit 1; }
  # The N simulated actors in one process (each its own thread and Zenoh session): N separate
  # processes would each hold a libtorch, which a small machine cannot spare 64 times.
  RUST_LOG=info "$BIN/omt-actor" --config "$CONFIG" --run-id "$run" --connect "tcp/127.0.0.1:$port" \
    --actor-id 0 --simulate-actors "$n" --simulate-rate "$RATE" 2>"$OUT/$run.actors.log" &
  pids=($!)
  # Every actor heard (actors_active counts those that sent rollouts in the last 5 s).
  heard=0
  for _ in $(seq 600); do
    heard=$(tail -n 1 "$dir/updates.jsonl" 2>/dev/null | python3 -c 'import json,sys; print(json.loads(sys.stdin.read() or "{}").get("actors_active", 0))' 2>/dev/null || echo 0)
    [ "$heard" -ge "$n" ] && break
    sleep 1
  done
  [ "$heard" -ge "$n" ] || echo "warning: only $heard of $n actors heard after 600 s; measuring anyway" >&2
  sleep "$WARM"
  first=$(sample "$dir" "$learner" "${pids[@]}")
  sleep "$SECS"
  last=$(sample "$dir" "$learner" "${pids[@]}")
  load=$(cut -d' ' -f1 /proc/loadavg)
  kill -TERM "${pids[@]}" 2>/dev/null || true
  wait "${pids[@]}" 2>/dev/null || true
  kill -TERM "$learner" 2>/dev/null || true
  wait "$learner" 2>/dev/null || true
  python3 - "$mode" "$n" "$RATE" "$tick" "$load" "$first" "$last" "$dir/summary.json" <<'PY'
import json, sys
mode, n, rate, tick, load, first, last, summary = sys.argv[1:]
a, b = json.loads(first), json.loads(last)
tick = float(tick)
secs = b["line"]["elapsed_s"] - a["line"]["elapsed_s"]
ca, cb = a["line"]["counters"], b["line"]["counters"]
d = lambda k: cb[k] - ca[k]
rollouts = d("accepted")
learner = (b["learner_ticks"] - a["learner_ticks"]) / tick
actors = (b["actor_ticks"] - a["actor_ticks"]) / tick
s = json.load(open(summary))
rejected = sum(s["counters"]["rejected"].values())
per_k = 1000 * learner / rollouts if rollouts else float("nan")
print(f"| {mode} | {n} | {rate} | {rollouts / secs:.0f} | {d('frames') / secs:.0f} | "
      f"{d('weights_published') / secs:.2f} | {100 * learner / secs:.0f} % | {per_k:.2f} | "
      f"{100 * actors / secs:.0f} % | {load} |")
if rejected:
    print(f"warning: the learner rejected {rejected} rollouts: {s['counters']['rejected']}", file=sys.stderr)
PY
done
