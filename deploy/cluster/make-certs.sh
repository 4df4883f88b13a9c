#!/usr/bin/env bash
# Makes the certificates and Zenoh config files of one omt cluster (docs/cluster.md), with openssl, one
# folder per holder so that each host gets only its own key:
#   ca/ca.pem, ca/ca.key            the cluster's CA; ca/ stays on the admin machine (no task reads it)
#   ca/subjects.txt                 every certificate made so far (name, common name, actor ids) and the
#                                   run: a later call adds to it, and the access list covers them all
#   learner/                        ca.pem, learner.pem / .key (CN omt-learner, a SAN per --learner-host),
#                                   learner-zenoh.json5: TLS with client certificates (mTLS) and the access
#                                   control (which certificate may put and read what)
#   actor-<i>/                      --actors N: ca.pem, actor-<i>.pem / .key, actor-<i>-zenoh.json5
#   host-<name>/                    --host NAME:IDS: one actor host's router and actors: ca.pem,
#                                   host-<name>.pem / .key (client and server: the router also serves
#                                   the host's actors on tls/127.0.0.1 with it), host-<name>-zenoh.json5
#                                   (the router: TLS to the learner, a loopback listener that requires
#                                   this certificate, and its own access control) and
#                                   host-<name>-actors-zenoh.json5 (the host's actors: TLS to the router)
#   client-<cn>/                    --client CN: a valid client certificate outside the access list (tests)
# Common names carry the run (--run RUN): omt-actor-<i>.<RUN>, omt-host-<name>.<RUN>, so a certificate of
# one run's list means nothing to another run's learner under the same CA (without --run: omt-actor-<i>,
# omt-host-<name>, any run id). Keys are EC P-256 in PKCS#8. Access control: a subject's certificate may
# put rollouts only on omt/<run>/rollout/<its ids> and heartbeats only on omt/<run>/stats/<its ids>,
# subscribe to omt/<run>/weights and omt/<run>/heartbeat and query omt/<run>/weights/latest; everything
# else is denied, so only the learner (which is not subject to its own access control) publishes
# weights, answers the weights query and sends the heartbeat.
# Running it again with the same --out keeps the CA and every earlier certificate and adds the new ones;
# a name already made with other actor ids, or another --run, is refused (the fix is named).
#
# usage: make-certs.sh --out DIR --learner-host HOST[,HOST...] (--actors N | --host NAME:IDS ...)
#                      [--run RUN] [--cert-path DIR] [--days N] [--client CN ...]
#   HOST      a DNS name or an IP address the actors use in tls/HOST:7447 (each becomes a SAN)
#   IDS       the actor ids of that host: 0-3, or 0,1,2, or 4-7,9
#   RUN       the run id in the access rules and the common names (default *: any run id)
#   --cert-path DIR   where each holder's folder will be on its host, written into its JSON5 file
#                     (default: the folder under --out itself)
set -euo pipefail

out="" learner_hosts="" actors="" run="*" cert_path="" days=365
hosts=() clients=()
die() { echo "make-certs.sh: $*" >&2; exit 1; }
while [[ $# -gt 0 ]]; do
  case "$1" in
    --out) out="$2"; shift 2 ;;
    --learner-host) learner_hosts="$2"; shift 2 ;;
    --actors) actors="$2"; shift 2 ;;
    --host) hosts+=("$2"); shift 2 ;;
    --client) clients+=("$2"); shift 2 ;;
    --run) run="$2"; shift 2 ;;
    --cert-path) cert_path="$2"; shift 2 ;;
    --days) days="$2"; shift 2 ;;
    -h|--help) sed -n '2,/^set /{/^#/p}' "$0"; exit 0 ;;
    *) die "unknown argument $1 (see --help)" ;;
  esac
done
[[ -n "$out" ]] || die "--out DIR is required"
[[ -n "$learner_hosts" ]] || die "--learner-host is required (the name or IP actors connect to)"
[[ -n "$actors" || ${#hosts[@]} -gt 0 ]] || die "give --actors N or at least one --host NAME:IDS"
[[ -z "$actors" || "$actors" =~ ^[0-9]+$ ]] || die "--actors takes a number"
[[ "$run" == "*" || "$run" =~ ^[A-Za-z0-9_.-]{1,128}$ ]] || die "--run: 1-128 characters of A-Z a-z 0-9 _ - ."
command -v openssl >/dev/null || die "openssl not found (apt-get install openssl)"
mkdir -p "$out"
out="$(cd "$out" && pwd)"
[[ -f "$out/ca.pem" && ! -f "$out/ca/ca.pem" ]] && die "$out holds a CA in the older flat layout (fix: \
mkdir $out/ca && mv $out/ca.pem $out/ca.key $out/ca/, then run this again to remake the folders)"
mkdir -p "$out/ca"
chmod 700 "$out/ca"
registry="$out/ca/subjects.txt"

# Expands 0-3,5 to "0 1 2 3 5".
expand_ids() {
  local part a b
  local -a ids=()
  IFS=',' read -ra parts <<<"$1"
  for part in "${parts[@]}"; do
    if [[ "$part" =~ ^([0-9]+)-([0-9]+)$ ]]; then
      a="${BASH_REMATCH[1]}" b="${BASH_REMATCH[2]}"
      (( a <= b )) || die "id range $part is backwards"
      for ((i = a; i <= b; i++)); do ids+=("$i"); done
    elif [[ "$part" =~ ^[0-9]+$ ]]; then
      ids+=("$part")
    else
      die "actor ids '$1': write 0-3 or 0,1,2"
    fi
  done
  echo "${ids[*]}"
}

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; chmod 600 "$1"; }

# sign NAME CN EXTENSIONS: NAME/NAME.key, NAME/NAME.pem signed by the CA, and NAME/ca.pem.
sign() {
  local name="$1" cn="$2" ext="$3" dir="$out/$1"
  mkdir -p "$dir"
  chmod 700 "$dir"
  key "$dir/$name.key"
  openssl req -new -key "$dir/$name.key" -subj "/O=omt/CN=$cn" -out "$dir/$name.csr" 2>/dev/null
  printf '%s\n' "$ext" >"$dir/$name.ext"
  openssl x509 -req -in "$dir/$name.csr" -CA "$out/ca/ca.pem" -CAkey "$out/ca/ca.key" -CAcreateserial \
    -days "$days" -sha256 -extfile "$dir/$name.ext" -out "$dir/$name.pem" 2>/dev/null
  rm -f "$dir/$name.csr" "$dir/$name.ext" "$out/ca/ca.srl"
  cp "$out/ca/ca.pem" "$dir/ca.pem"
}

# Where holder NAME's files are on its host.
path_of() { echo "${cert_path:-$out/$1}"; }

if [[ ! -f "$out/ca/ca.pem" ]]; then
  key "$out/ca/ca.key"
  openssl req -x509 -new -key "$out/ca/ca.key" -sha256 -days "$days" -subj "/O=omt/CN=omt cluster CA" \
    -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" -out "$out/ca/ca.pem" 2>/dev/null
  echo "run $run" >"$registry"
else
  echo "make-certs.sh: reusing the CA in $out/ca" >&2
  made_for="$(sed -n 's/^run //p' "$registry" 2>/dev/null | head -n 1)"
  [[ "$made_for" == "$run" ]] || die "$out was made for --run '$made_for', not '$run' (fix: pass --run $made_for, or use another --out for another run)"
fi

sans=()
IFS=',' read -ra names <<<"$learner_hosts"
for h in "${names[@]}"; do
  if [[ "$h" =~ ^[0-9.]+$ || "$h" == *:* ]]; then sans+=("IP:$h"); else sans+=("DNS:$h"); fi
done
server_ext="basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth
subjectAltName=$(IFS=','; echo "${sans[*]}")"
client_ext="basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"
# A host router's certificate is also the server certificate of its loopback listener, which the host's
# actors verify by the address they connect to (tls/127.0.0.1:7448).
host_ext="basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=IP:127.0.0.1,DNS:localhost"
if [[ -f "$out/learner/learner.pem" ]]; then
  echo "make-certs.sh: keeping the learner certificate in $out/learner (delete that folder to remake it)" >&2
else
  sign learner omt-learner "$server_ext"
fi

suffix=""
[[ "$run" != "*" ]] && suffix=".$run"
# new subjects: "file-name common-name ids..."
subjects=()
if [[ -n "$actors" ]]; then
  for ((i = 0; i < actors; i++)); do subjects+=("actor-$i omt-actor-$i$suffix $i"); done
fi
for h in "${hosts[@]}"; do
  [[ "$h" == *:* ]] || die "--host $h: write NAME:IDS, for example node1:0-3"
  name="${h%%:*}"
  [[ "$name" =~ ^[A-Za-z0-9_.-]+$ ]] || die "--host $h: the name takes A-Z a-z 0-9 _ - ."
  subjects+=("host-$name omt-host-$name$suffix $(expand_ids "${h#*:}")")
done

client_json() {
  local at
  at="$(path_of "$1")"
  cat <<JSON
{
  // Zenoh config of $2 (made by deploy/cluster/make-certs.sh): TLS to the learner (or, for a host's
  // actors, to their host router) with this certificate; omt merges its own settings onto it.
  transport: { link: { tls: {
    root_ca_certificate: "$at/ca.pem",
    connect_certificate: "$at/$1.pem",
    connect_private_key: "$at/$1.key",
    // Send the certificate (the learner requires one) and check the learner's name.
    enable_mtls: true,
    verify_name_on_connect: true,
  } } },
}
JSON
}

# The Zenoh config of host router $1 (common name $2, actor ids $3...): TLS to the learner as
# client_json's, a loopback listener that only this host's certificate may use (its key is readable by
# the host's omt user alone), and access control, so that of the sessions on this host only the host's
# own actors act, with an actor's rights, and only the learner publishes weights and the heartbeat.
router_json() {
  local at file="$1" cn="$2" keys="" id
  shift 2
  at="$(path_of "$file")"
  for id in "$@"; do keys+="\"omt/$run/rollout/$id\", \"omt/$run/stats/$id\", "; done
  cat <<JSON
{
  // Zenoh config of the host router of $cn (made by deploy/cluster/make-certs.sh; docs/cluster.md):
  // TLS to the learner with this host's certificate, and a listener for the host's actors on
  // tls/127.0.0.1:7448 that requires the same certificate; omt merges its own settings onto it.
  transport: { link: { tls: {
    root_ca_certificate: "$at/ca.pem",
    connect_certificate: "$at/$file.pem",
    connect_private_key: "$at/$file.key",
    listen_certificate: "$at/$file.pem",
    listen_private_key: "$at/$file.key",
    // Send the certificate to the learner and require one from every local session; check names.
    enable_mtls: true,
    verify_name_on_connect: true,
  } } },
  // Who may do what through this router, by certificate; everything else is denied.
  access_control: {
    enabled: true,
    default_permission: "deny",
    rules: [
      // The learner publishes the weights and the heartbeat and answers the weights query...
      { id: "from-learner", permission: "allow", flows: ["ingress"], messages: ["put", "reply", "declare_queryable"],
        key_exprs: ["omt/$run/weights", "omt/$run/weights/latest", "omt/$run/heartbeat"] },
      { id: "learner-subscribes", permission: "allow", flows: ["ingress"], messages: ["declare_subscriber"],
        key_exprs: ["omt/$run/rollout/*", "omt/$run/stats/*"] },
      // ...and receives this host's rollouts and heartbeats, its subscriptions and queries.
      { id: "to-learner", permission: "allow", flows: ["egress"], messages: ["put"],
        key_exprs: [${keys%, }] },
      { id: "learner-reads", permission: "allow", flows: ["egress"], messages: ["declare_subscriber", "query"],
        key_exprs: ["omt/$run/weights", "omt/$run/weights/latest", "omt/$run/heartbeat"] },
      // The host's actors read the weights and the heartbeat (the rights the learner gives this host)...
      { id: "read-in", permission: "allow", flows: ["ingress"], messages: ["declare_subscriber", "query"],
        key_exprs: ["omt/$run/weights", "omt/$run/weights/latest", "omt/$run/heartbeat"] },
      { id: "read-out", permission: "allow", flows: ["egress"], messages: ["put", "reply", "declare_queryable"],
        key_exprs: ["omt/$run/weights", "omt/$run/weights/latest", "omt/$run/heartbeat"] },
      { id: "subscribers", permission: "allow", flows: ["egress"], messages: ["declare_subscriber"],
        key_exprs: ["omt/$run/rollout/*", "omt/$run/stats/*"] },
      // ...and put rollouts and heartbeats only under this host's actor ids.
      { id: "own", permission: "allow", flows: ["ingress"], messages: ["put"], key_exprs: [${keys%, }] },
    ],
    subjects: [
      { id: "learner", cert_common_names: ["omt-learner"] },
      { id: "local", cert_common_names: ["$cn"] },
    ],
    policies: [
      { rules: ["from-learner", "learner-subscribes", "to-learner", "learner-reads"], subjects: ["learner"] },
      { rules: ["read-in", "read-out", "subscribers", "own"], subjects: ["local"] },
    ],
  },
}
JSON
}

# New subjects join the registry; one already there is kept when its ids are the same.
for s in "${subjects[@]}"; do
  read -r file cn ids <<<"$s"
  earlier="$(grep "^$file " "$registry" || true)"
  if [[ -n "$earlier" ]]; then
    [[ "$earlier" == "$s" ]] || die "$file was made before as '${earlier#* }', not '$cn $ids' (fix: give the \
host another name, or delete $out/$file and its line in $registry to remake it)"
    if [[ "$file" == host-* && ! -f "$out/$file/$file-actors-zenoh.json5" ]]; then
      die "$file was made by an older make-certs.sh, without the router's loopback listener (fix: delete \
$out/$file and its line in $registry, run this again, and copy the new $file/ folder to its host)"
    fi
    echo "make-certs.sh: keeping $file" >&2
    continue
  fi
  if [[ "$file" == host-* ]]; then
    sign "$file" "$cn" "$host_ext"
    # shellcheck disable=SC2086 # the ids are words
    router_json "$file" "$cn" $ids >"$out/$file/$file-zenoh.json5"
    client_json "$file" "$cn" >"$out/$file/$file-actors-zenoh.json5"
  else
    sign "$file" "$cn" "$client_ext"
    client_json "$file" "$cn" >"$out/$file/$file-zenoh.json5"
  fi
  echo "$s" >>"$registry"
done
for cn in "${clients[@]}"; do
  [[ "$cn" =~ ^[A-Za-z0-9_.-]+$ ]] || die "--client $cn: the name takes A-Z a-z 0-9 _ - ."
  sign "client-$cn" "$cn" "$client_ext"
  client_json "client-$cn" "$cn" >"$out/client-$cn/client-$cn-zenoh.json5"
done

# The access list covers every subject of the registry, earlier calls' too.
rules="" subject_list="" policies="" all_cns="" count=0
while read -r file cn ids; do
  [[ "$file" == run ]] && continue
  count=$((count + 1))
  keys=""
  for id in $ids; do keys+="\"omt/$run/rollout/$id\", \"omt/$run/stats/$id\", "; done
  rules+="      { id: \"own-$cn\", permission: \"allow\", flows: [\"ingress\"], messages: [\"put\"], key_exprs: [${keys%, }] },
"
  subject_list+="      { id: \"$cn\", cert_common_names: [\"$cn\"] },
"
  policies+="      { rules: [\"own-$cn\"], subjects: [\"$cn\"] },
"
  all_cns+="\"$cn\", "
done <"$registry"
(( count > 0 )) || die "no actor or host certificate in $registry (fix: give --actors N or --host NAME:IDS)"

learner_at="$(path_of learner)"
cat >"$out/learner/learner-zenoh.json5" <<JSON
{
  // Zenoh config of the learner (made by deploy/cluster/make-certs.sh; docs/cluster.md). omt merges its
  // own settings (mode router, listen endpoints, sizes) onto it; listen on tls/0.0.0.0:7447.
  transport: { link: { tls: {
    root_ca_certificate: "$learner_at/ca.pem",
    listen_certificate: "$learner_at/learner.pem",
    listen_private_key: "$learner_at/learner.key",
    // Client certificates are required: a session without one cannot connect.
    enable_mtls: true,
    verify_name_on_connect: true,
  } } },
  // Who may do what, by the common name of the client certificate; everything else is denied.
  access_control: {
    enabled: true,
    default_permission: "deny",
    rules: [
      // Actors and host routers subscribe to the weights and the learner's heartbeat and query the latest
      // weights...
      { id: "read-in", permission: "allow", flows: ["ingress"], messages: ["declare_subscriber", "query"],
        key_exprs: ["omt/$run/weights", "omt/$run/weights/latest", "omt/$run/heartbeat"] },
      // ...and the learner sends them these (the learner itself is not subject to this list).
      { id: "read-out", permission: "allow", flows: ["egress"], messages: ["put", "reply", "declare_queryable"],
        key_exprs: ["omt/$run/weights", "omt/$run/weights/latest", "omt/$run/heartbeat"] },
      // They may tell that the learner subscribes to rollouts and heartbeats.
      { id: "subscribers", permission: "allow", flows: ["egress"], messages: ["declare_subscriber"],
        key_exprs: ["omt/$run/rollout/*", "omt/$run/stats/*"] },
      // Each certificate puts rollouts and heartbeats only under its own actor ids.
$rules    ],
    subjects: [
      { id: "actors", cert_common_names: [${all_cns%, }] },
$subject_list    ],
    policies: [
      { rules: ["read-in", "read-out", "subscribers"], subjects: ["actors"] },
$policies    ],
  },
}
JSON
echo "make-certs.sh: $out holds the CA (ca/, keep it on this machine), the learner's folder (${sans[*]}) and $count actor or host folder(s), all in the access list" >&2
