# Sourced by deploy/bench_e2e.sh and deploy/bench_scale.sh.
# learner_port LOG: waits (up to 60 s) until the learner whose log is LOG, started with
# `--listen tcp/127.0.0.1:0`, logs the port it listens on, and prints it; prints nothing when it never
# does (the caller stops with the log's name).
learner_port() {
  local log=$1 port=""
  for _ in $(seq 300); do
    port=$(grep -o 'listening on \["tcp/127.0.0.1:[0-9]*' "$log" 2>/dev/null | grep -o '[0-9]*$' || true)
    [ -n "$port" ] && break
    sleep 0.2
  done
  echo "$port"
}
