# The certificates, as Secrets: the keys shown are the files make-certs.sh writes into each holder's
# folder, and no Secret holds ca.key. Fill them from the files rather than committing keys: the
# learner's with
#   kubectl -n omt create secret generic omt-learner-tls --from-file=certs/learner/ca.pem \
#     --from-file=certs/learner/learner.pem --from-file=certs/learner/learner.key
# and one per actor, omt-actor-<id>-tls holding only the folder certs/actor-<id>/ (the one below is
# actor 0's), with
#   deploy/cluster/k8s/actor-jobs.sh --certs certs --secrets | kubectl -n omt create -f -
# This file documents their shape and is what `kubectl apply` would need.
apiVersion: v1
kind: Secret
metadata:
  name: omt-learner-tls
  labels: {app.kubernetes.io/name: omt}
type: Opaque
stringData:
  ca.pem: "<certs/learner/ca.pem>"
  learner.pem: "<certs/learner/learner.pem>"
  learner.key: "<certs/learner/learner.key>"
---
apiVersion: v1
kind: Secret
metadata:
  name: omt-actor-0-tls
  labels: {app.kubernetes.io/name: omt, app.kubernetes.io/component: actor, omt/actor-id: "0"}
type: Opaque
stringData:
  ca.pem: "<certs/actor-0/ca.pem>"
  actor-0.pem: "<certs/actor-0/actor-0.pem>"
  actor-0.key: "<certs/actor-0/actor-0.key>"
  actor-0-zenoh.json5: "<certs/actor-0/actor-0-zenoh.json5>"
