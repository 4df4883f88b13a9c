#!/usr/bin/env bash
# Makes the certificates and Zenoh config files of one omt cluster (docs/cluster.md), with openssl:
#   ca.pem / ca.key                 the cluster's CA (keep ca.key offline; only ca.pem goes to the hosts)
#   learner.pem / learner.key       the learner's server certificate: CN omt-learner, a SAN per --learner-host
#   actor-<i>.pem / .key            one client certificate per actor (--actors N): CN omt-actor-<i>
#   host-<name>.pem / .key          or one per actor host (--host NAME:IDS): CN omt-host-<name>
#   client-<cn>.pem / .key          --client CN: a valid client certificate outside the access list (tests)
#   learner-zenoh.json5             the learner's Zenoh config: TLS with client certificates (mTLS) and the
#                                   access control (which certificate may put and read what)
#   actor-<i>-zenoh.json5, host-<name>-zenoh.json5, client-<cn>-zenoh.json5
#                                   the Zenoh config of each client: the CA and its own certificate
# Keys are EC P-256 in PKCS#8. Access control: a subject's certificate may put rollouts only on
# omt/<run>/rollout/<its ids>, put stats on omt/<run>/stats, subscribe to omt/<run>/weights and
# omt/<run>/heartbeat and query omt/<run>/weights/latest; everything else is denied, so only the learner
# (which is not subject to its own access control) publishes weights, answers the weights query and sends
# the heartbeat.
#
# usage: make-certs.sh --out DIR --learner-host HOST[,HOST...] (--actors N | --host NAME:IDS ...)
#                      [--run RUN] [--cert-path DIR] [--days N] [--client CN ...]
#   HOST      a DNS name or an IP address the actors use in tls/HOST:7447 (each becomes a SAN)
#   IDS       the actor ids of that host: 0-3, or 0,1,2, or 4-7,9
#   RUN       the run id in the access rules (default *: any run, still one actor id per certificate)
#   --cert-path DIR   where the files will be on the hosts, written into the JSON5 files (default: --out)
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
cert_path="${cert_path:-$out}"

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

# sign NAME CN EXTENSIONS: NAME.key, NAME.pem signed by the CA.
sign() {
  local name="$1" cn="$2" ext="$3"
  key "$out/$name.key"
  openssl req -new -key "$out/$name.key" -subj "/O=omt/CN=$cn" -out "$out/$name.csr" 2>/dev/null
  printf '%s\n' "$ext" >"$out/$name.ext"
  openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
    -days "$days" -sha256 -extfile "$out/$name.ext" -out "$out/$name.pem" 2>/dev/null
  rm -f "$out/$name.csr" "$out/$name.ext"
}

if [[ ! -f "$out/ca.pem" ]]; then
  key "$out/ca.key"
  openssl req -x509 -new -key "$out/ca.key" -sha256 -days "$days" -subj "/O=omt/CN=omt cluster CA" \
    -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" -out "$out/ca.pem" 2>/dev/null
else
  echo "make-certs.sh: reusing the CA in $out/ca.pem" >&2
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
sign learner omt-learner "$server_ext"

# subjects: "file-name common-name ids..."
subjects=()
if [[ -n "$actors" ]]; then
  for ((i = 0; i < actors; i++)); do subjects+=("actor-$i omt-actor-$i $i"); done
fi
for h in "${hosts[@]}"; do
  [[ "$h" == *:* ]] || die "--host $h: write NAME:IDS, for example node1:0-3"
  name="${h%%:*}"
  [[ "$name" =~ ^[A-Za-z0-9_.-]+$ ]] || die "--host $h: the name takes A-Z a-z 0-9 _ - ."
  subjects+=("host-$name omt-host-$name $(expand_ids "${h#*:}")")
done

client_json() {
  cat <<JSON
{
  // Zenoh config of $2 (made by deploy/cluster/make-certs.sh): TLS to the learner with this client's
  // certificate; omt merges its own settings (mode, endpoints, sizes) onto it.
  transport: { link: { tls: {
    root_ca_certificate: "$cert_path/ca.pem",
    connect_certificate: "$cert_path/$1.pem",
    connect_private_key: "$cert_path/$1.key",
    // Send the certificate (the learner requires one) and check the learner's name.
    enable_mtls: true,
    verify_name_on_connect: true,
  } } },
}
JSON
}

rules="" subject_list="" policies="" all_cns=""
for s in "${subjects[@]}"; do
  read -r file cn ids <<<"$s"
  sign "$file" "$cn" "$client_ext"
  client_json "$file" "$cn" >"$out/$file-zenoh.json5"
  keys=""
  for id in $ids; do keys+="\"omt/$run/rollout/$id\", "; done
  rules+="      { id: \"rollouts-$cn\", permission: \"allow\", flows: [\"ingress\"], messages: [\"put\"], key_exprs: [${keys%, }] },
"
  subject_list+="      { id: \"$cn\", cert_common_names: [\"$cn\"] },
"
  policies+="      { rules: [\"rollouts-$cn\"], subjects: [\"$cn\"] },
"
  all_cns+="\"$cn\", "
done
for cn in "${clients[@]}"; do
  [[ "$cn" =~ ^[A-Za-z0-9_.-]+$ ]] || die "--client $cn: the name takes A-Z a-z 0-9 _ - ."
  sign "client-$cn" "$cn" "$client_ext"
  client_json "client-$cn" "$cn" >"$out/client-$cn-zenoh.json5"
done

cat >"$out/learner-zenoh.json5" <<JSON
{
  // Zenoh config of the learner (made by deploy/cluster/make-certs.sh; docs/cluster.md). omt merges its
  // own settings (mode router, listen endpoints, sizes) onto it; listen on tls/0.0.0.0:7447.
  transport: { link: { tls: {
    root_ca_certificate: "$cert_path/ca.pem",
    listen_certificate: "$cert_path/learner.pem",
    listen_private_key: "$cert_path/learner.key",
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
      // They may tell that the learner subscribes to rollouts, and put their stats.
      { id: "rollout-subscriber", permission: "allow", flows: ["egress"], messages: ["declare_subscriber"],
        key_exprs: ["omt/$run/rollout/*"] },
      { id: "stats", permission: "allow", flows: ["ingress"], messages: ["put"], key_exprs: ["omt/$run/stats"] },
      // Each certificate puts rollouts only under its own actor ids.
$rules    ],
    subjects: [
      { id: "actors", cert_common_names: [${all_cns%, }] },
$subject_list    ],
    policies: [
      { rules: ["read-in", "read-out", "rollout-subscriber", "stats"], subjects: ["actors"] },
$policies    ],
  },
}
JSON
rm -f "$out/ca.srl"
echo "make-certs.sh: wrote the CA, learner (${sans[*]}), ${#subjects[@]} client certificate(s) and their Zenoh configs into $out" >&2
