#!/usr/bin/env bash
# The actors of one host (or one scheduler task) of an omt cluster run, one entry point for Slurm,
# Kubernetes and hand-started hosts (docs/cluster.md).
#
# Its identity, the index, comes from --index, else SLURM_PROCID (a Slurm task), else
# JOB_COMPLETION_INDEX (a Kubernetes Indexed Job), else 0. It runs --actors K actors with ids
# index*K .. index*K+K-1 (plus --first-id).
#   Without --host-router each actor connects to the learner itself with its own certificate
#   (actor-<id>-zenoh.json5 from make-certs.sh --actors N).
#   With --host-router it first starts this host's Zenoh router (omt-actor --host-router, certificate
#   host-<index>-zenoh.json5 from make-certs.sh --host <index>:IDS), which alone connects to the learner;
#   the actors connect to it on loopback (tcp/127.0.0.1:7448), so the learner sends each weights version
#   once to this host instead of once per actor.
# Actors reconnect by themselves when the learner or the network goes away; SIGTERM stops them all.
#
# usage: actor.sh --config FILE --connect ENDPOINT [--certs DIR] [--index N] [--actors K]
#                 [--first-id N] [--host-router] [--run-id ID] [-- more omt-actor arguments]
# Every flag has an environment variable (flags win): OMT_CONFIG, OMT_CONNECT (the learner, for example
# tls/learner.example:7447), OMT_CERTS, OMT_INDEX, OMT_ACTORS, OMT_FIRST_ID, OMT_HOST_ROUTER=1,
# OMT_RUN_ID, OMT_ZENOH_DIR (where the *-zenoh.json5 files are, default the --certs folder),
# OMT_ROUTER_PORT (7448), and OMT_BIN, the folder of the omt binaries (default: where omt-actor is on PATH, else
# target/release of this checkout).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
config="${OMT_CONFIG:-}" connect="${OMT_CONNECT:-}" certs="${OMT_CERTS:-}" run_id="${OMT_RUN_ID:-}"
index="${OMT_INDEX:-${SLURM_PROCID:-${JOB_COMPLETION_INDEX:-0}}}"
actors="${OMT_ACTORS:-1}" first_id="${OMT_FIRST_ID:-0}" host_router="${OMT_HOST_ROUTER:-0}"
router_port="${OMT_ROUTER_PORT:-7448}" zenoh_dir="${OMT_ZENOH_DIR:-}"
extra=()
die() { echo "actor.sh: $*" >&2; exit 1; }
while [[ $# -gt 0 ]]; do
  case "$1" in
    --config) config="$2"; shift 2 ;;
    --connect) connect="$2"; shift 2 ;;
    --certs) certs="$2"; shift 2 ;;
    --index) index="$2"; shift 2 ;;
    --actors) actors="$2"; shift 2 ;;
    --first-id) first_id="$2"; shift 2 ;;
    --host-router) host_router=1; shift ;;
    --run-id) run_id="$2"; shift 2 ;;
    --) shift; extra=("$@"); break ;;
    -h|--help) sed -n '2,/^set /{/^#/p}' "$0"; exit 0 ;;
    *) die "unknown argument $1 (see --help)" ;;
  esac
done
[[ -n "$config" && -f "$config" ]] || die "--config FILE (or OMT_CONFIG) is required and must exist"
[[ -n "$connect" ]] || die "--connect ENDPOINT (or OMT_CONNECT) is required: the learner, e.g. tls/10.0.0.1:7447"
for v in index actors first_id; do
  [[ "${!v}" =~ ^[0-9]+$ ]] || die "--${v//_/-} must be a number, not '${!v}'"
done
(( actors >= 1 )) || die "--actors must be at least 1"

bin="${OMT_BIN:-}"
if [[ -z "$bin" ]]; then
  if command -v omt-actor >/dev/null; then bin="$(dirname "$(command -v omt-actor)")"
  else bin="$here/../../target/release"; fi
fi
[[ -x "$bin/omt-actor" ]] || die "$bin/omt-actor not found (fix: cargo build --release --bins, or set OMT_BIN)"

zenoh_dir="${zenoh_dir:-$certs}"
zenoh_file() {
  [[ -n "$certs" ]] || return 0
  [[ -f "$zenoh_dir/$1-zenoh.json5" ]] || die "$zenoh_dir/$1-zenoh.json5 not found (fix: deploy/cluster/make-certs.sh $2)"
  echo "$zenoh_dir/$1-zenoh.json5"
}

pids=()
stop() {
  trap - TERM INT
  for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
  wait || true
  exit 0
}
trap stop TERM INT
common=(--config "$config")
[[ -n "$run_id" ]] && common+=(--run-id "$run_id")

first=$((first_id + index * actors))
if [[ "$host_router" == 1 ]]; then
  router_args=(--host-router --config "$config" --connect "$connect" --listen "tcp/127.0.0.1:$router_port")
  file="$(zenoh_file "host-$index" "--host $index:$first-$((first + actors - 1))")"
  [[ -n "$file" ]] && router_args+=(--zenoh-config "$file")
  "$bin/omt-actor" "${router_args[@]}" &
  pids+=($!)
  echo "actor.sh: host router $index (pid ${pids[0]}) for actors $first-$((first + actors - 1))" >&2
fi
for ((id = first; id < first + actors; id++)); do
  args=("${common[@]}" --actor-id "$id")
  if [[ "$host_router" == 1 ]]; then
    args+=(--connect "tcp/127.0.0.1:$router_port")
  else
    args+=(--connect "$connect")
    file="$(zenoh_file "actor-$id" "--actors $((id + 1))")"
    [[ -n "$file" ]] && args+=(--zenoh-config "$file")
  fi
  "$bin/omt-actor" "${args[@]}" "${extra[@]}" &
  pids+=($!)
done
echo "actor.sh: index $index runs actors $first-$((first + actors - 1)) (pids ${pids[*]})" >&2
# The first process to exit ends this entry point (the scheduler restarts it); the others are stopped.
wait -n || true
echo "actor.sh: a process exited; stopping the others" >&2
stop
