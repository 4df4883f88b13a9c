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
#   the actors connect to it on loopback, so the learner sends each weights version once to this host
#   instead of once per actor. The loopback listener is TLS that requires the host's certificate
#   (tls/127.0.0.1:7448; the actors use host-<index>-actors-zenoh.json5), so another user of a shared
#   node cannot use the router; without --certs it is plain TCP, which needs --insecure.
# Actors reconnect by themselves when the learner or the network goes away; SIGTERM stops them all
# (exit 0).
# Each process (router and actors) is supervised here, with the policy of the one-host launch
# (omt-learner train --local-actors): one that exits non-zero is restarted after a wait of 1 s that
# doubles up to 60 s (back to 1 s after a run of 60 s or more), each actor start with the next
# --incarnation. After OMT_MAX_RESTARTS (5) failures in a row, each within 60 s of its start, this
# script stops the others and exits 1, so that Kubernetes and Slurm see a failed task. A process that
# exits 0 (an actor done with --max-steps) is not restarted; the script exits 0 when all have.
#
# usage: actor.sh --config FILE --connect ENDPOINT [--certs DIR] [--index N] [--actors K]
#                 [--first-id N] [--host-router] [--run-id ID] [--insecure] [-- more omt-actor arguments]
#   --insecure    passed to every omt-actor: plain TCP on the router's loopback listener (no --certs) or
#                 on a peer actor's non-loopback listener is refused without it
# Every flag has an environment variable (flags win): OMT_CONFIG, OMT_CONNECT (the learner, for example
# tls/learner.example:7447), OMT_CERTS, OMT_INDEX, OMT_ACTORS, OMT_FIRST_ID, OMT_HOST_ROUTER=1,
# OMT_RUN_ID, OMT_INSECURE=1, OMT_ZENOH_DIR (where the *-zenoh.json5 files are, default the --certs folder),
# OMT_ROUTER_PORT (7448), OMT_MAX_RESTARTS (5), OMT_RESTART_WAIT_MS (the first wait, 1000), and OMT_BIN, the folder of the omt binaries (default: where omt-actor is on PATH, else
# target/release of this checkout).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
config="${OMT_CONFIG:-}" connect="${OMT_CONNECT:-}" certs="${OMT_CERTS:-}" run_id="${OMT_RUN_ID:-}"
index="${OMT_INDEX:-${SLURM_PROCID:-${JOB_COMPLETION_INDEX:-0}}}"
actors="${OMT_ACTORS:-1}" first_id="${OMT_FIRST_ID:-0}" host_router="${OMT_HOST_ROUTER:-0}"
router_port="${OMT_ROUTER_PORT:-7448}" zenoh_dir="${OMT_ZENOH_DIR:-}" insecure="${OMT_INSECURE:-0}"
max_restarts="${OMT_MAX_RESTARTS:-5}" restart_wait_ms="${OMT_RESTART_WAIT_MS:-1000}"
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
    --insecure) insecure=1; shift ;;
    --) shift; extra=("$@"); break ;;
    -h|--help) sed -n '2,/^set /{/^#/p}' "$0"; exit 0 ;;
    *) die "unknown argument $1 (see --help)" ;;
  esac
done
[[ -n "$config" && -f "$config" ]] || die "--config FILE (or OMT_CONFIG) is required and must exist"
[[ -n "$connect" ]] || die "--connect ENDPOINT (or OMT_CONNECT) is required: the learner, e.g. tls/10.0.0.1:7447"
for v in index actors first_id max_restarts restart_wait_ms; do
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
# The Zenoh config file $2 (default $1-zenoh.json5) of holder $1: in the folder itself (a holder's folder
# copied to its host) or in its sub-folder (make-certs.sh's --out tree); $3 is make-certs.sh's flag.
zenoh_file() {
  [[ -n "$certs" ]] || return 0
  local f name="${2:-$1-zenoh.json5}"
  for f in "$zenoh_dir/$name" "$zenoh_dir/$1/$name"; do
    [[ -f "$f" ]] && { echo "$f"; return 0; }
  done
  die "$zenoh_dir/$name not found, nor $zenoh_dir/$1/$name (fix: deploy/cluster/make-certs.sh $3, and copy its $1/ folder)"
}

# Runs one process (`supervise NAME INCARNATION-FLAG COMMAND...`), restarting it as the header says.
# INCARNATION-FLAG 1 appends --incarnation N (the starts of this id before), 0 does not (the router).
supervise() {
  local name="$1" incarnated="$2"; shift 2
  local child="" rc wait_ms="$restart_wait_ms" failures=0 incarnation=0 started
  trap '[[ -n "$child" ]] && kill -TERM "$child" 2>/dev/null; wait; exit 0' TERM
  while :; do
    started=$SECONDS
    if [[ "$incarnated" == 1 ]]; then "$@" --incarnation "$incarnation" & else "$@" & fi
    child=$!
    wait "$child" && rc=0 || rc=$?
    child=""
    (( rc == 0 )) && { echo "actor.sh: $name finished" >&2; exit 0; }
    if (( SECONDS - started >= 60 )); then failures=0 wait_ms="$restart_wait_ms"; fi
    failures=$((failures + 1))
    if (( failures > max_restarts )); then
      echo "actor.sh: $name exited with status $rc, $failures failures in a row: giving up (OMT_MAX_RESTARTS=$max_restarts)" >&2
      exit 1
    fi
    echo "actor.sh: $name exited with status $rc; restarting in $((wait_ms / 1000)).$(printf %03d $((wait_ms % 1000))) s (failure $failures of $max_restarts)" >&2
    sleep "$((wait_ms / 1000)).$(printf %03d $((wait_ms % 1000)))" & child=$!
    wait "$child" || true
    child=""
    wait_ms=$((wait_ms * 2 > 60000 ? 60000 : wait_ms * 2))
    incarnation=$((incarnation + 1))
  done
}

pids=()
# Stops every supervisor (each stops its process) and exits with status $1.
stop() {
  trap - TERM INT
  for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
  wait || true
  exit "${1:-0}"
}
trap 'stop 0' TERM INT
common=(--config "$config")
[[ -n "$run_id" ]] && common+=(--run-id "$run_id")
[[ "$insecure" == 1 ]] && common+=(--insecure)

first=$((first_id + index * actors))
if [[ "$host_router" == 1 ]]; then
  # The host's actors reach the router over TLS with the host's certificate (plain TCP without --certs).
  local_endpoint="$([[ -n "$certs" ]] && echo tls || echo tcp)/127.0.0.1:$router_port"
  host_fix="--host $index:$first-$((first + actors - 1))"
  router_args=(--host-router --config "$config" --connect "$connect" --listen "$local_endpoint")
  [[ "$insecure" == 1 ]] && router_args+=(--insecure)
  file="$(zenoh_file "host-$index" "" "$host_fix")"
  [[ -n "$file" ]] && router_args+=(--zenoh-config "$file")
  actors_file="$(zenoh_file "host-$index" "host-$index-actors-zenoh.json5" "$host_fix")"
  supervise "host router $index" 0 "$bin/omt-actor" "${router_args[@]}" &
  pids+=($!)
  echo "actor.sh: host router $index (pid ${pids[0]}) for actors $first-$((first + actors - 1))" >&2
fi
for ((id = first; id < first + actors; id++)); do
  args=("${common[@]}" --actor-id "$id")
  if [[ "$host_router" == 1 ]]; then
    args+=(--connect "$local_endpoint")
    [[ -n "$actors_file" ]] && args+=(--zenoh-config "$actors_file")
  else
    args+=(--connect "$connect")
    file="$(zenoh_file "actor-$id" "" "--actors $((id + 1))")"
    [[ -n "$file" ]] && args+=(--zenoh-config "$file")
  fi
  supervise "actor $id" 1 "$bin/omt-actor" "${args[@]}" "${extra[@]}" &
  pids+=($!)
done
echo "actor.sh: index $index runs actors $first-$((first + actors - 1)) (pids ${pids[*]})" >&2
# A supervisor that gave up ends this entry point with a failure (the others are stopped); one whose
# process finished leaves the others running.
running=${#pids[@]}
while (( running > 0 )); do
  wait -n && rc=0 || rc=$?
  if (( rc != 0 )); then
    echo "actor.sh: a process failed for good; stopping the others" >&2
    stop 1
  fi
  running=0
  for p in "${pids[@]}"; do kill -0 "$p" 2>/dev/null && running=$((running + 1)); done
done
exit 0
