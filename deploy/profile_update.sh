#!/usr/bin/env bash
# Where the learner update's CPU time goes, libtorch op by op, in f32 and in bf16, on a real stream.
#
#   bash deploy/profile_update.sh [config]      (default config/bench-omt32.toml: OMT-32, quick rooms)
#
# 1. Records the batches of a short serial-mode training run (`omt-learner train --serial
#    --record-rollouts`: real episodes, real window lengths, real batch shapes).
# 2. Replays them with `omt-learner replay` (the learner alone, one thread) under `perf record`, once
#    per `learner.precision` (f32, bf16), back to back.
# 3. Prints a table per precision: replay frames/s, and the share of the update's CPU samples by class
#    (matrix-product kernels of MKL (f32) and oneDNN (bf16, JIT-compiled, seen by perf as unnamed code),
#    oneDNN kernel compilation (inclusive: everything under dnnl_primitive_create), element-wise and
#    copy loops, normalisation, memory allocation and page faults, libtorch's dispatch and autograd
#    bookkeeping, other). Shares of samples are CPU time, which other work on a shared machine barely
#    moves; the frames/s are wall time (read them as a ratio of the two rows).
#
# Environment: SECS (replay seconds per precision, default 40), RECORD_S (serial training seconds,
# default 120), OUT (default /tmp/omt-profile). Needs `perf` (Debian: apt-get install linux-perf) and the
# release binaries (cargo build --release --bins).
set -euo pipefail
cd "$(dirname "$0")/.."
CONFIG=${1:-config/bench-omt32.toml}
SECS=${SECS:-40}
OUT=${OUT:-/tmp/omt-profile}
BIN=target/release
command -v perf >/dev/null || { echo "perf is missing (fix: apt-get install linux-perf)" >&2; exit 1; }
[ -x "$BIN/omt-learner" ] || { echo "missing $BIN/omt-learner (fix: cargo build --release --bins)" >&2; exit 1; }
source deploy/config_precision.sh
rm -rf "$OUT" && mkdir -p "$OUT"
echo "recording ${RECORD_S:-120} s of serial training with $CONFIG ..." >&2
"$BIN/omt-learner" train --config "$CONFIG" --serial --max-seconds "${RECORD_S:-120}" --record-after-s 10 \
  --record-rollouts "$OUT/stream.rec" --run-dir "$OUT/run" >"$OUT/train.out" 2>"$OUT/train.log"
for precision in f32 bf16; do
  conf="$OUT/$precision.toml"
  with_precision "$CONFIG" "$precision" "$conf"
  echo "replaying in $precision under perf ($SECS s) ..." >&2
  perf record -q -F 499 -g -o "$OUT/$precision.perf" "$BIN/omt-learner" replay --config "$conf" \
    --rollouts "$OUT/stream.rec" --seconds "$SECS" >"$OUT/$precision.json" 2>"$OUT/$precision.replay.log"
  perf report -i "$OUT/$precision.perf" --no-children --sort dso,symbol --stdio -g none 2>/dev/null >"$OUT/$precision.self.txt"
  perf report -i "$OUT/$precision.perf" --children --sort symbol --stdio -g none 2>/dev/null >"$OUT/$precision.children.txt"
done
python3 - "$OUT" "$CONFIG" <<'PY'
import json, re, sys
out, config = sys.argv[1:]
CLASSES = [
    ("matrix products (MKL, named oneDNN)", r"mkl_blas|sgemm|gemm_|brgemm_kernel_execute|jit_brgemm.*(execute|kernel_t::operator)"),
    ("oneDNN JIT kernels (unnamed code)", r"^\[unknown\]|^0x|\[JIT\]"),
    ("oneDNN kernel compilation (self)", r"Xbyak|jit_generator|create_primitive|primitive_hashing|lru_cache|jit_brgemm.*generate|_uker_"),
    ("element-wise and copies", r"VectorizedLoop|TensorIterator|copy_kernel|mkl_vml|loop_2d|memmove|memcpy|memset|vectorized|cpu_kernel|reduce|_fill|cat_serial|index_|gather|scatter|random|bernoulli|softmax|max_pool"),
    ("LayerNorm", r"LayerNorm|RowwiseMoments|layer_norm"),
    ("allocation and page faults", r"malloc|_int_free|unlink_chunk|cfree|page_fault|mm_fault|clear_page|do_anonymous_page|alloc_pages|madvise|munmap|mmap"),
    ("dispatch, autograd and tensor bookkeeping", r"c10::|at::_ops|OperatorEntry|Dispatcher|autograd|TensorImpl|intrusive_ptr|at::TensorBase|at::impl|SymInt|IValue|std::|KernelFunction|torch::"),
]
def self_shares(path):
    shares = {c: 0.0 for c, _ in CLASSES}
    shares["other"] = 0.0
    for line in open(path):
        m = re.match(r"\s*([0-9.]+)%\s+(\S+)\s+\[[.k]\]\s+(.*)$", line)
        if not m:
            continue
        pct, dso, sym = float(m.group(1)), m.group(2), m.group(3).strip()
        key = sym if not dso.startswith("[unknown]") else "[unknown]"
        for c, pat in CLASSES:
            if re.search(pat, key):
                shares[c] += pct
                break
        else:
            shares["other"] += pct
    return shares
def inclusive(path, name):
    for line in open(path):
        m = re.match(r"\s*([0-9.]+)%\s+[0-9.]+%\s+\[[.k]\]\s+(\S+)", line)
        if m and m.group(2) == name:
            return float(m.group(1))
    return 0.0
rows = {}
for p in ("f32", "bf16"):
    rep = json.load(open(f"{out}/{p}.json"))
    rows[p] = (rep, self_shares(f"{out}/{p}.self.txt"), inclusive(f"{out}/{p}.children.txt", "dnnl_primitive_create"))
f32, bf16 = rows["f32"][0], rows["bf16"][0]
print(f"{config}: replay of a recorded serial-mode stream, {f32['rollouts_per_update']:.1f} rollouts per update, "
      f"{100 * f32['real_fraction']:.0f} % real steps; one libtorch thread")
print()
print(f"| | f32 | bf16 |")
print(f"|---|---|---|")
print(f"| replay frames/s | {f32['fps']:.0f} | {bf16['fps']:.0f} (x{bf16['fps'] / f32['fps']:.2f}) |")
for c in [c for c, _ in CLASSES] + ["other"]:
    print(f"| {c} | {rows['f32'][1][c]:.1f} % | {rows['bf16'][1][c]:.1f} % |")
print(f"| oneDNN kernel compilation, inclusive (dnnl_primitive_create) | {rows['f32'][2]:.1f} % | {rows['bf16'][2]:.1f} % |")
PY
