#!/usr/bin/env bash
# The learner of an omt cluster run, one entry point for Slurm, Kubernetes and hand-started hosts
# (docs/cluster.md). It runs `omt-learner train` as a Zenoh router listening on --listen with TLS client
# certificates (the learner's Zenoh config from deploy/cluster/make-certs.sh), and resumes by itself when
# its run folder already holds a checkpoint (a requeued Slurm job, a restarted Kubernetes pod). SIGTERM
# is passed on: the learner writes a final checkpoint before it exits.
#
# usage: learner.sh --config FILE --run-dir DIR [--certs DIR] [--listen ENDPOINT] [--insecure]
#                   [-- more omt-learner train arguments]
# Every flag has an environment variable (flags win): OMT_CONFIG, OMT_RUN_DIR, OMT_CERTS, OMT_LISTEN,
# OMT_INSECURE=1, OMT_ZENOH_DIR (where learner-zenoh.json5 is, default the --certs folder), and OMT_BIN, the folder of the omt binaries (default: where omt-learner is on PATH,
# else target/release of this checkout).
#   --certs DIR   the folder of the certificates and learner-zenoh.json5; without it the learner
#                 listens in plain TCP, which omt-learner refuses on a non-loopback address unless
#                 --insecure is given
#   --listen      default tls/0.0.0.0:7447 with --certs, tcp/127.0.0.1:7447 without
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
config="${OMT_CONFIG:-}" run_dir="${OMT_RUN_DIR:-}" certs="${OMT_CERTS:-}" listen="${OMT_LISTEN:-}"
insecure="${OMT_INSECURE:-0}" zenoh_dir="${OMT_ZENOH_DIR:-}"
extra=()
die() { echo "learner.sh: $*" >&2; exit 1; }
while [[ $# -gt 0 ]]; do
  case "$1" in
    --config) config="$2"; shift 2 ;;
    --run-dir) run_dir="$2"; shift 2 ;;
    --certs) certs="$2"; shift 2 ;;
    --listen) listen="$2"; shift 2 ;;
    --insecure) insecure=1; shift ;;
    --) shift; extra=("$@"); break ;;
    -h|--help) sed -n '2,/^set /{/^#/p}' "$0"; exit 0 ;;
    *) die "unknown argument $1 (see --help)" ;;
  esac
done
[[ -n "$config" ]] || die "--config FILE (or OMT_CONFIG) is required"
[[ -f "$config" ]] || die "config $config not found"
[[ -n "$run_dir" ]] || die "--run-dir DIR (or OMT_RUN_DIR) is required: a fixed folder, so a restart resumes"

bin="${OMT_BIN:-}"
if [[ -z "$bin" ]]; then
  if command -v omt-learner >/dev/null; then bin="$(dirname "$(command -v omt-learner)")"
  else bin="$here/../../target/release"; fi
fi
[[ -x "$bin/omt-learner" ]] || die "$bin/omt-learner not found (fix: cargo build --release --bins, or set OMT_BIN)"

args=(train --config "$config" --run-dir "$run_dir")
if [[ -n "$certs" ]]; then
  zenoh_dir="${zenoh_dir:-$certs}"
  # The learner's folder itself, or make-certs.sh's --out tree holding it.
  file="$zenoh_dir/learner-zenoh.json5"
  [[ -f "$file" ]] || file="$zenoh_dir/learner/learner-zenoh.json5"
  [[ -f "$file" ]] || die "$zenoh_dir/learner-zenoh.json5 not found (fix: deploy/cluster/make-certs.sh, and pass its learner/ folder)"
  args+=(--zenoh-config "$file" --listen "${listen:-tls/0.0.0.0:7447}")
else
  args+=(--listen "${listen:-tcp/127.0.0.1:7447}")
fi
[[ "$insecure" == 1 ]] && args+=(--insecure)
if compgen -G "$run_dir/ckpt-*.safetensors" >/dev/null; then
  echo "learner.sh: $run_dir holds a checkpoint: resuming" >&2
  args+=(--resume)
fi

"$bin/omt-learner" "${args[@]}" "${extra[@]}" &
child=$!
trap 'kill -TERM "$child" 2>/dev/null' TERM INT
# wait returns early when a trapped signal arrives; wait again for the learner's final checkpoint.
while kill -0 "$child" 2>/dev/null; do wait "$child" || true; done
wait "$child"
