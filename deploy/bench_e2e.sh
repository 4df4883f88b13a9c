#!/usr/bin/env bash
# End-to-end throughput table: one learner and N actors (separate processes over Zenoh on loopback) for
# N in ACTORS (default "1 2 4"), each for SECS seconds (default 40), in two modes:
#   train   - the learner trains (the real run),
#   consume - the learner only accepts and counts rollouts (`--consume-only`): what the actors and the
#             transport deliver without a learner to wait for.
# Prints a markdown table: learner frames/s (steady state, after a 5 s warm-up); in train mode also the
# learner's capacity on the very batches it trained on in that steady state (recorded with
# --record-rollouts --record-after-s 5 and replayed afterwards by `omt-learner replay` with nothing else
# running) and the share of it the run reached; the actors' own steps/s, Zenoh bytes per step and the share of actor time spent publishing
# (encode + put) and paused by the learner's flow control. Synthetic learner capacity is
# `cargo bench -p omt-learner --bench capacity`.
#
# Each train row runs once per learner precision in PRECISIONS (default "f32 bf16", `learner.precision`),
# the precisions of one actor count back to back, so their ratio is measured under the same load; the
# consume rows do not update and run once (f32). The actors act in f32 (`actor.precision`: docs/models.md).
#
# Late training: with RESUME_FROM=<run folder> every train row starts from that run's newest checkpoint
# (copied into the row's own folder; the run itself is not touched), so the row sees the episode lengths
# and memory windows of late training rather than those of a fresh network. The medium preset's rows
# need it (`config/medium.toml`: a medium run of the same model at 1.5M frames or more); the script
# stops with the command that makes such a run when RESUME_FROM is missing or holds no checkpoint.
#
# Configs: config/quick.toml (default; OMT-4, one actor of 8 environments), config/bench-omt32.toml
# (OMT-32 on the quick rooms), config/bench-paper.toml (the paper preset on the quick rooms: OMT-32,
# one environment per actor at nice 19, dropout 0.1 with keyed masks; the actor's batch-1 step bounds
# it), config/medium.toml with RESUME_FROM.
#
# Environment: SECS, ACTORS, MODES (default "train consume"), PRECISIONS (default "f32 bf16"),
# LEARNER_THREADS (the learner's libtorch threads, default 1), OUT, RECORD_MB (default 800),
# RESUME_FROM.
# Usage: bash deploy/bench_e2e.sh [config]   (default config/quick.toml; builds nothing: run
#        `cargo build --release --bins` first)
set -euo pipefail
cd "$(dirname "$0")/.."
CONFIG=${1:-config/quick.toml}
SECS=${SECS:-40}
ACTORS=${ACTORS:-"1 2 4"}
BIN=target/release
OUT=${OUT:-/tmp/omt-bench}
for b in omt-learner omt-actor; do
  [ -x "$BIN/$b" ] || { echo "missing $BIN/$b (fix: cargo build --release --bins)" >&2; exit 1; }
done
resume_ckpt=""
if [ -n "${RESUME_FROM:-}" ]; then
  resume_ckpt=$(ls "$RESUME_FROM"/ckpt-*.safetensors 2>/dev/null | sort | tail -n 1 || true)
  [ -n "$resume_ckpt" ] && [ -f "$RESUME_FROM/config.toml" ] || {
    echo "RESUME_FROM=$RESUME_FROM holds no run folder with a checkpoint (config.toml and ckpt-*.safetensors) (fix: point it at the folder of a run trained with the model of $CONFIG)" >&2
    exit 1
  }
elif grep -q '^preset = "medium"' "$CONFIG"; then
  echo "the medium rows start from a late-training checkpoint: set RESUME_FROM to the folder of a medium run of this model at 1.5M frames or more (fix: $BIN/omt-learner train --config $CONFIG --local-actors 2 --max-frames 1500000 --run-dir runs/bench-medium, then RESUME_FROM=runs/bench-medium bash deploy/bench_e2e.sh $CONFIG)" >&2
  exit 1
fi
rm -rf "$OUT" && mkdir -p "$OUT"
source deploy/config_precision.sh
source deploy/learner_port.sh
echo "| mode | precision | actors | learner frames/s | learner alone on the same batches | share | actors' steps/s (sum) | bytes/step | publishing % | paused % |"
echo "|---|---|---|---|---|---|---|---|---|---|"
for mode in ${MODES:-train consume}; do
  for n in $ACTORS; do
   precisions=${PRECISIONS:-"f32 bf16"}
   [ "$mode" = consume ] && precisions=f32
   for precision in $precisions; do
    run="$mode-$precision-$n"
    CONF="$OUT/$run.toml"
    with_precision "$CONFIG" "$precision" "$CONF"
    extra=()
    [ "$mode" = consume ] && extra=(--consume-only)
    [ "$mode" = train ] && extra=(--record-rollouts "$OUT/$run.rec" --record-max-mb "${RECORD_MB:-800}" --record-after-s 5)
    if [ -n "$resume_ckpt" ] && [ "$mode" = train ]; then
      # The row's own copy of the run: the checkpoint and the config it was trained with (the row's
      # precision differs from it only in what the network does not read).
      mkdir -p "$OUT/$run" && cp "$resume_ckpt" "$RESUME_FROM/config.toml" "$OUT/$run/"
      extra+=(--resume --allow-config-change)
    fi
    RUST_LOG=info "$BIN/omt-learner" train --config "$CONF" --run-dir "$OUT/$run" \
      --listen tcp/127.0.0.1:0 --threads "${LEARNER_THREADS:-1}" --max-seconds $((SECS + 20)) "${extra[@]}" >"$OUT/$run.learner.out" 2>"$OUT/$run.learner.log" &
    learner=$!
    port=$(learner_port "$OUT/$run.learner.log")
    [ -n "$port" ] || { echo "learner did not start; see $OUT/$run.learner.log" >&2; exit 1; }
    pids=()
    for i in $(seq 0 $((n - 1))); do
      RUST_LOG=info "$BIN/omt-actor" --config "$CONF" --run-id "$run" --connect "tcp/127.0.0.1:$port" \
        --actor-id "$i" 2>"$OUT/$run.actor$i.log" &
      pids+=($!)
    done
    sleep "$SECS"
    kill -TERM "${pids[@]}" 2>/dev/null || true
    wait "${pids[@]}" 2>/dev/null || true
    kill -TERM "$learner" 2>/dev/null || true
    wait "$learner" 2>/dev/null || true
    alone=""
    if [ "$mode" = train ]; then
      "$BIN/omt-learner" replay --config "$CONF" --rollouts "$OUT/$run.rec" \
        --threads "${LEARNER_THREADS:-1}" >"$OUT/$run.replay.json" 2>"$OUT/$run.replay.log"
      alone="$OUT/$run.replay.json"
      rm -f "$OUT/$run.rec"
    fi
    python3 - "$OUT" "$run" "$mode" "$n" "$alone" "$precision" <<'PY'
import json, re, sys, glob
out, run, mode, n, alone, precision = sys.argv[1:]
ups = [json.loads(l) for l in open(f"{out}/{run}/updates.jsonl")]
steady = [u for u in ups if u["elapsed_s"] >= 5.0] or ups
fps = (steady[-1]["frames"] - steady[0]["frames"]) / max(steady[-1]["elapsed_s"] - steady[0]["elapsed_s"], 1e-9)
rates, bytes_, pub, paused = [], [], [], []
for log in glob.glob(f"{out}/{run}.actor*.log"):
    text = open(log).read()
    m = re.search(r"\(([0-9.]+) steps/s\).*?([0-9.]+) bytes/step published, time publishing ([0-9.]+) %, paused by the learner ([0-9.]+) %", text)
    if m:
        rates.append(float(m.group(1))); bytes_.append(float(m.group(2))); pub.append(float(m.group(3))); paused.append(float(m.group(4)))
avg = lambda xs: sum(xs) / len(xs) if xs else float("nan")
cap = share = ""
if alone:
    rep = json.load(open(alone))
    cap = f"{rep['fps']:.0f} ({100 * rep['real_fraction']:.0f} % real steps)"
    share = f"{100 * fps / rep['fps']:.0f} %"
print(f"| {mode} | {precision} | {n} | {fps:.0f} | {cap} | {share} | {sum(rates):.0f} | {avg(bytes_):.0f} | {avg(pub):.1f} | {avg(paused):.1f} |")
PY
   done
  done
done
