#!/usr/bin/env bash
# Prints the Kubernetes manifests of an omt cluster run's actors (docs/cluster.md): one Job per actor,
# each of whose pods mounts the Secret omt-actor-<id>-tls and nothing else of the certificates, so that
# a compromised actor pod holds its own key and no other. With --secrets it prints those Secrets
# instead, each made of exactly the files of its actor-<id>/ folder from make-certs.sh: ca.pem,
# actor-<id>.pem, actor-<id>.key and actor-<id>-zenoh.json5 (never ca.key, nor another actor's file).
# Each pod runs deploy/cluster/actor.sh for one actor (OMT_INDEX=<id>, OMT_ACTORS=1), connecting to
# the learner itself without a host router, with the Zenoh config of its Secret (under OMT_CERTS). Its container is restarted in place on a failure
# (restartPolicy OnFailure, up to backoffLimit 100 times per actor): actor.sh exits 1 once its own
# restarts of omt-actor are spent, and 0 on SIGTERM or when its actor is done.
#
# usage: actor-jobs.sh (--actors N | --certs DIR) [--secrets]
#   --actors N    the Jobs of actors 0 .. N-1 (the folders of make-certs.sh --actors N)
#   --certs DIR   the Jobs of the actor-<id>/ folders in DIR, the --out folder of make-certs.sh, which
#                 must have been run with --cert-path /etc/omt/certs (where each pod mounts its Secret)
#   --secrets     with --certs: print the Secrets instead of the Jobs (create them before the Jobs,
#                 with kubectl create rather than apply, which would copy each key into an annotation)
set -euo pipefail
mount=/etc/omt/certs
actors="" certs="" secrets=0
die() { echo "actor-jobs.sh: $*" >&2; exit 1; }
while [[ $# -gt 0 ]]; do
  case "$1" in
    --actors|--certs)
      [[ $# -ge 2 ]] || die "$1 needs a value (fix: --actors N or --certs DIR, see --help)"
      if [[ "$1" == --actors ]]; then actors="$2"; else certs="$2"; fi
      shift 2 ;;
    --secrets) secrets=1; shift ;;
    -h|--help) sed -n '2,/^set /{/^#/p}' "$0"; exit 0 ;;
    *) die "unknown argument $1 (see --help)" ;;
  esac
done
[[ -n "$actors" || -n "$certs" ]] || die "give --actors N (the Jobs of actors 0 .. N-1) or --certs DIR (the --out folder of make-certs.sh)"
[[ -z "$actors" || -z "$certs" ]] || die "give --actors N or --certs DIR, not both (with --certs the ids are its actor-<id>/ folders)"
(( secrets == 0 )) || [[ -n "$certs" ]] || die "--secrets needs --certs DIR: each Secret is made of the files of one actor-<id>/ folder (fix: --certs DIR --secrets)"

ids=()
if [[ -n "$actors" ]]; then
  [[ "$actors" =~ ^[0-9]+$ ]] && (( 10#$actors >= 1 )) \
    || die "--actors takes a number of actors, at least 1, not '$actors' (fix: for example --actors 4)"
  for ((i = 0; i < 10#$actors; i++)); do ids+=("$i"); done
else
  [[ -d "$certs" ]] || die "--certs $certs is not a folder (fix: the --out folder of deploy/cluster/make-certs.sh)"
  command -v openssl >/dev/null || die "openssl not found, needed to read the certificates (apt-get install openssl)"
  while read -r id; do ids+=("$id"); done < <(
    for d in "$certs"/actor-*/; do
      d="${d%/}" && [[ "${d##*/}" =~ ^actor-([0-9]+)$ ]] && echo "${BASH_REMATCH[1]}"
    done | sort -n)
  if (( ${#ids[@]} == 0 )); then
    host="" && compgen -G "$certs/host-*/" >/dev/null && host="; its host-<name>/ folders are for host routers, which these Jobs do not run"
    die "--certs $certs holds no actor-<id>/ folder$host (fix: deploy/cluster/make-certs.sh --out $certs --cert-path $mount --actors N --learner-host ...)"
  fi
fi

# The files of actor $1's folder that its Secret holds.
actor_files() { echo ca.pem "actor-$1.pem" "actor-$1.key" "actor-$1-zenoh.json5"; }

# Checks that actor $1's folder holds them all, that the certificate is that actor's, and that its Zenoh
# config names them where the pod mounts them.
check_folder() {
  local id="$1" dir="$certs/actor-$1" name="actor-$1" f cn
  for f in $(actor_files "$id"); do
    [[ -f "$dir/$f" ]] || die "$dir/$f is missing (fix: delete $dir and its line in $certs/ca/subjects.txt, then run make-certs.sh again)"
  done
  cn="$(openssl x509 -noout -subject -nameopt RFC2253 -in "$dir/$name.pem" | sed -n 's/.*CN=\([^,]*\).*/\1/p')"
  [[ "$cn" == "omt-$name" || "$cn" == "omt-$name".* ]] \
    || die "$dir/$name.pem is the certificate of '$cn', not of actor $id (fix: give every actor its own folder from make-certs.sh, unrenamed)"
  grep -q "connect_private_key: \"$mount/$name.key\"" "$dir/$name-zenoh.json5" \
    || die "$dir/$name-zenoh.json5 does not name its key under $mount, where the pod mounts its Secret (fix: make the actor folders with --cert-path $mount: delete $dir and its line in $certs/ca/subjects.txt, then run make-certs.sh --out $certs --cert-path $mount --actors N ... again)"
}

labels() { echo "{app.kubernetes.io/name: omt, app.kubernetes.io/component: actor, omt/actor-id: \"$1\"}"; }

secret() {
  local id="$1" f
  cat <<YAML
---
apiVersion: v1
kind: Secret
metadata:
  name: omt-actor-$id-tls
  labels: $(labels "$id")
type: Opaque
data:
YAML
  for f in $(actor_files "$id"); do echo "  $f: $(base64 <"$certs/actor-$id/$f" | tr -d '\n')"; done
}

# The rooms (env.dataset_dir) come from a read-only volume that every pod mounts; the config from
# configmap.yaml. An actor holds no state: the Jobs are deleted once the learner's budget is spent.
job() {
  local id="$1"
  cat <<YAML
---
apiVersion: batch/v1
kind: Job
metadata:
  name: omt-actor-$id
  labels: $(labels "$id")
spec:
  backoffLimit: 100
  template:
    metadata:
      labels: $(labels "$id")
    spec:
      restartPolicy: OnFailure
      containers:
        - name: actor
          image: omt:latest
          command: ["/opt/omt/deploy/cluster/actor.sh"]
          env:
            - {name: OMT_CONFIG, value: /etc/omt/config/run.toml}
            - {name: OMT_CONNECT, value: "tls/omt-learner:7447"}
            - {name: OMT_CERTS, value: $mount}
            - {name: OMT_INDEX, value: "$id"}
            - {name: OMT_ACTORS, value: "1"}
            - {name: OMT_BIN, value: /opt/omt/target/release}
          resources:
            requests: {cpu: "1", memory: 1Gi}
          volumeMounts:
            - {name: config, mountPath: /etc/omt/config, readOnly: true}
            - {name: certs, mountPath: $mount, readOnly: true}
            - {name: rooms, mountPath: /data/rooms, readOnly: true}
      volumes:
        - name: config
          configMap: {name: omt-config}
        - name: certs
          secret: {secretName: omt-actor-$id-tls, defaultMode: 0400}
        - name: rooms
          persistentVolumeClaim: {claimName: omt-rooms, readOnly: true}
YAML
}

# Every folder is checked before anything is printed, so that a bad one stops the whole output rather
# than what a pipe into kubectl has already created.
if [[ -n "$certs" ]]; then
  for id in "${ids[@]}"; do check_folder "$id"; done
fi
echo "# Made by deploy/cluster/k8s/actor-jobs.sh for actors ${ids[*]}."
for id in "${ids[@]}"; do
  if (( secrets )); then secret "$id"; else job "$id"; fi
done
