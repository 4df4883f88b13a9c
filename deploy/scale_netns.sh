#!/usr/bin/env bash
# Scale by simulation across network namespaces (docs/cluster.md, "Scale"), as root: one consume-only
# learner (it receives, decodes, validates, queues and counts rollouts and publishes weights versions,
# but does not train) in its own namespace, HOSTS actor "hosts" (default 8) in theirs, joined by veth
# pairs on a bridge in the private 10.213.78.0/24, each host started through deploy/cluster/actor.sh
# (which supervises and restarts its processes) with one actor process of PER_HOST (default 8)
# simulated actors (`omt-actor --simulate-actors PER_HOST --simulate-rate RATE`: real environments,
# rollouts, heartbeats, pauses and weights, uniform random actions instead of the model's, one Zenoh
# session per actor), plain TCP (--insecure). Two modes:
#   fanout [SECS]   - two arms, the hosts with their host routers, then every actor a direct client of
#                     the learner; each waits until the learner hears all actors, then measures SECS
#                     seconds (default 60): the learner's veth transmit bytes per weights version
#                     published, and the copies of the weights that makes.
#   churn SECONDS   - one run of SECONDS with host routers and churn: every CHURN_S seconds (default 60)
#                     the actor process of a random host (its PER_HOST simulated actors) is killed with
#                     SIGKILL (actor.sh restarts it, with the next --incarnation), and every
#                     CUT_EVERY seconds (default 600, first at half of it) one host's cable is cut for
#                     CUT_S seconds (default 30), the hosts in turn. The learner's RSS every 30 s; at the
#                     end the accounting identity of summary.json, what the actors said they published
#                     against what the learner received, and the RSS after the warm-up (WARMUP, default
#                     the tenth of SECONDS, at least 120 s) against its largest later value.
#
#   sudo bash deploy/scale_netns.sh fanout 60
#   sudo bash deploy/scale_netns.sh churn 3600        (an hour; OUT/churn.json holds the figures)
#
# Environment: HOSTS, PER_HOST, RATE (rollouts/s per simulated actor, default 2), CONFIG (default
# config/quick.toml), OUT (default runs/scale), CHURN_S, CUT_EVERY, CUT_S, WARMUP, BIN (the folder of
# the binaries, default target/release). Needs the release
# binaries (cargo build --release --workspace --bins), the config's rooms and `ip` (iproute2).
set -euo pipefail
cd "$(dirname "$0")/.."
mode=${1:-}
secs=${2:-}
case "$mode" in
  fanout) secs=${secs:-60} ;;
  churn) [[ -n "$secs" ]] || { echo "usage: deploy/scale_netns.sh churn SECONDS (for example 3600)" >&2; exit 1; } ;;
  *) echo "usage: sudo bash deploy/scale_netns.sh fanout [SECS] | churn SECONDS (got mode '$mode')" >&2; exit 1 ;;
esac
HOSTS=${HOSTS:-8} PER_HOST=${PER_HOST:-8} RATE=${RATE:-2} CONFIG=${CONFIG:-config/quick.toml}
OUT=${OUT:-runs/scale} CHURN_S=${CHURN_S:-60} CUT_EVERY=${CUT_EVERY:-600} CUT_S=${CUT_S:-30}
WARMUP=${WARMUP:-$(( secs / 10 > 120 ? secs / 10 : 120 ))}
for v in secs HOSTS PER_HOST CHURN_S CUT_EVERY CUT_S WARMUP; do
  [[ "${!v}" =~ ^[0-9]+$ && "${!v}" -gt 0 ]] || { echo "$v must be a whole number above 0, not '${!v}'" >&2; exit 1; }
done
(( HOSTS <= 200 )) || { echo "HOSTS=$HOSTS: at most 200 hosts fit the /24 (fix: fewer hosts)" >&2; exit 1; }
[[ $(id -u) == 0 ]] || { echo "network namespaces need root (fix: sudo bash deploy/scale_netns.sh $mode $secs)" >&2; exit 1; }
command -v ip >/dev/null || { echo "no ip command (fix: install iproute2)" >&2; exit 1; }
BIN=${BIN:-target/release}
for b in omt-learner omt-actor; do
  [ -x "$BIN/$b" ] || { echo "missing $BIN/$b (fix: cargo build --release --workspace --bins)" >&2; exit 1; }
done
BIN=$(cd "$BIN" && pwd)
[ -f "$CONFIG" ] || { echo "no config $CONFIG (fix: pass CONFIG=an existing config file)" >&2; exit 1; }
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
SUBNET=10.213.78
tag=$(( $$ % 100000 ))
NS_S=omts$tag NS_L=omtl$tag
host_ns() { echo "omth$1x$tag"; }

groups=() made=()
cleanup() {
  set +e
  for g in "${groups[@]}"; do kill -TERM -- "-$g" 2>/dev/null; done
  sleep 2
  for g in "${groups[@]}"; do kill -KILL -- "-$g" 2>/dev/null; done
  for ns in "${made[@]}"; do ip netns del "$ns"; done
}
trap cleanup EXIT

# The switch, the learner's namespace and the hosts', one veth pair each into the bridge.
net_up() {
  local ns i port addr
  for ns in "$NS_S" "$NS_L" $(for ((i = 0; i < HOSTS; i++)); do host_ns "$i"; done); do
    ip netns add "$ns"; made+=("$ns")
    ip -n "$ns" link set lo up
  done
  ip -n "$NS_S" link add br0 type bridge
  ip -n "$NS_S" link set br0 up
  for ((i = -1; i < HOSTS; i++)); do
    if (( i < 0 )); then ns=$NS_L port=pl addr=1; else ns=$(host_ns "$i") port=p$i addr=$((10 + i)); fi
    ip -n "$NS_S" link add "$port" type veth peer name eth0 netns "$ns"
    ip -n "$NS_S" link set "$port" master br0
    ip -n "$NS_S" link set "$port" up
    ip -n "$ns" addr add "$SUBNET.$addr/24" dev eth0
    ip -n "$ns" link set eth0 up
  done
}

# start NAME NS COMMAND...: COMMAND in namespace NS in its own process group, stderr into OUT/NAME.log;
# sets $started to its pid (the group's id).
start() {
  local name=$1 ns=$2; shift 2
  setsid ip netns exec "$ns" env RUST_LOG=info OMT_BIN="$BIN" "$@" </dev/null >/dev/null 2>"$OUT/$name.log" &
  started=$!
  groups+=("$started")
}

# arm NAME ROUTERS(0|1) PORT: a learner listening on PORT and the hosts; sets $learner, $run_dir and
# $hosts (their groups).
arm() {
  local name=$1 routers=$2 port=$3 i flags=()
  run_dir=$OUT/$name
  rm -rf "$run_dir"
  start "$name.learner" "$NS_L" "$BIN/omt-learner" train --config "$CONFIG" --run-dir "$run_dir" \
    --consume-only --listen "tcp/$SUBNET.1:$port" --insecure --threads 1 --max-seconds $((secs + 3600)) --wait-for-actors
  learner=$started
  (( routers )) && flags=(--host-router)
  hosts=()
  for ((i = 0; i < HOSTS; i++)); do
    # One supervised actor process per host holding the host's PER_HOST simulated actors (ids
    # i*PER_HOST on): one libtorch per host instead of one per actor.
    start "$name.host$i" "$(host_ns "$i")" bash deploy/cluster/actor.sh --config "$CONFIG" \
      --connect "tcp/$SUBNET.1:$port" --index "$i" --actors 1 --first-id $((i * (PER_HOST - 1))) \
      --run-id "$name" --insecure "${flags[@]}" -- --simulate-actors "$PER_HOST" --simulate-rate "$RATE"
    hosts+=("$started")
  done
}

last_line() { tail -n 1 "$run_dir/updates.jsonl" 2>/dev/null || true; }
field() { python3 -c "import json,sys; t=sys.stdin.read().strip(); print(json.loads(t)$1 if t else 0)"; }

# Waits (up to 15 minutes) until the learner has heard every actor within 5 s.
wait_heard() {
  local want=$((HOSTS * PER_HOST)) heard=0
  for _ in $(seq 900); do
    heard=$(last_line | field '["actors_active"]')
    (( heard >= want )) && return 0
    sleep 1
  done
  echo "warning: the learner heard $heard of $want actors after 15 minutes; measuring anyway" >&2
}

learner_tx() { ip netns exec "$NS_L" cat /sys/class/net/eth0/statistics/tx_bytes; }

# Stops the hosts (the actors' last heartbeats reach the learner), then the learner (summary.json).
stop_arm() {
  local g
  for g in "${hosts[@]}"; do kill -TERM -- "-$g" 2>/dev/null || true; done
  sleep 10
  kill -TERM -- "-$learner" 2>/dev/null || true
  for _ in $(seq 60); do kill -0 "$learner" 2>/dev/null || break; sleep 1; done
}

net_up
if [[ "$mode" == fanout ]]; then
  echo "| topology | actors (hosts x per host) | learner egress per version | copies of the weights | versions in the window | rollouts/s | load |"
  echo "|---|---|---|---|---|---|---|"
  for topology in routers direct; do
    # Each arm its own port: the previous learner's closed connections may still hold its own.
    if [[ $topology == routers ]]; then arm fanout-routers 1 7447; else arm fanout-direct 0 7457; fi
    wait_heard
    sleep 10
    a_line=$(last_line) a_tx=$(learner_tx)
    sleep "$secs"
    b_line=$(last_line) b_tx=$(learner_tx)
    load=$(cut -d' ' -f1 /proc/loadavg)
    stop_arm
    weight_bytes=$(grep -o 'weights: [0-9]* bytes' "$OUT/fanout-$topology.learner.log" | grep -o '[0-9]*' | head -n 1 || true)
    python3 - "$topology" "$HOSTS" "$PER_HOST" "$a_line" "$b_line" "$a_tx" "$b_tx" "$weight_bytes" "$load" <<'PY'
import json, sys
topology, hosts, per, a, b, a_tx, b_tx, size, load = sys.argv[1:]
a, b = json.loads(a), json.loads(b)
versions = b["counters"]["weights_published"] - a["counters"]["weights_published"]
secs = b["elapsed_s"] - a["elapsed_s"]
rollouts = b["counters"]["accepted"] - a["counters"]["accepted"]
per_version = (int(b_tx) - int(a_tx)) / max(versions, 1)
copies = f"{per_version / int(size):.2f}" if size else "?"
print(f"| {topology} | {int(hosts) * int(per)} ({hosts} x {per}) | {per_version / 1e6:.2f} MB | "
      f"{copies} | {versions} | {rollouts / secs:.0f} | {load} |")
PY
  done
  exit 0
fi

# churn
arm churn 1 7447
wait_heard
start_s=$SECONDS
kills=0 cuts=0 next_kill=$CHURN_S next_cut=$((CUT_EVERY / 2)) cut_until=0 cut_host=0 next_rss=0
rss_file=$OUT/churn.rss
: >"$rss_file"
while (( SECONDS - start_s < secs )); do
  t=$((SECONDS - start_s))
  if (( t >= next_rss )); then
    echo "$t $(awk '/VmRSS/{print $2}' "/proc/$learner/status")" >>"$rss_file"
    next_rss=$((next_rss + 30))
  fi
  if (( t >= next_kill )); then
    # The actor process of a random host (not its router), by pid, within this script's groups.
    g=${hosts[$((RANDOM % HOSTS))]}
    victim=$(ps -o pid=,args= --sid "$g" | awk '/omt-actor/ && /--simulate-rate/ {print $1}' | shuf -n 1 || true)
    [[ -n "$victim" ]] && kill -KILL "$victim" 2>/dev/null && kills=$((kills + 1))
    next_kill=$((next_kill + CHURN_S))
  fi
  if (( cut_until == 0 && t >= next_cut )); then
    ip -n "$NS_S" link set "p$cut_host" down
    echo "$t: host $cut_host cut for $CUT_S s" >&2
    cut_until=$((t + CUT_S)) cuts=$((cuts + 1)) next_cut=$((next_cut + CUT_EVERY))
  elif (( cut_until > 0 && t >= cut_until )); then
    ip -n "$NS_S" link set "p$cut_host" up
    cut_until=0 cut_host=$(((cut_host + 1) % HOSTS))
  fi
  sleep 1
done
(( cut_until > 0 )) && ip -n "$NS_S" link set "p$cut_host" up && sleep 15
stop_arm
python3 - "$run_dir/summary.json" "$rss_file" "$WARMUP" "$secs" "$kills" "$cuts" "$HOSTS" "$PER_HOST" "$RATE" "$OUT/churn.json" <<'PY'
import json, sys
summary, rss_file, warmup, secs, kills, cuts, hosts, per, rate, out = sys.argv[1:]
s = json.load(open(summary))
rss = [tuple(map(int, l.split())) for l in open(rss_file) if l.strip()]
after = [kb for t, kb in rss if t >= int(warmup)]
c, a = s["counters"], s["actors"]
fig = {
    "seconds": int(secs), "actors": int(hosts) * int(per), "hosts": int(hosts), "rate_per_actor": float(rate),
    "kills": int(kills), "cuts": int(cuts),
    "balanced": s["accounting"]["balanced"], "identity": s["accounting"]["identity"],
    "received": c["received"], "accepted": c["accepted"], "rejected": c["rejected"],
    "dropped_stale": c["dropped_stale"], "weights_published": c["weights_published"],
    "actor_processes": a["processes"], "actors_published": a["published"], "actors_lost": a["lost"],
    "published_not_received": a["published"] - c["received"],
    "rss_kb_after_warmup": after[0] if after else None, "rss_kb_max_after": max(after) if after else None,
    "rss_kb_last": rss[-1][1] if rss else None,
}
if after:
    fig["rss_growth_after_warmup_pct"] = round(100 * (max(after) - after[0]) / after[0], 2)
json.dump(fig, open(out, "w"), indent=1)
print(json.dumps(fig, indent=1))
PY
