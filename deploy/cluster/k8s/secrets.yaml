# The certificates, as Secrets (the keys shown are the files make-certs.sh writes; fill them with
#   kubectl -n omt create secret generic omt-learner-tls --from-file=certs/ca.pem \
#     --from-file=certs/learner.pem --from-file=certs/learner.key
#   kubectl -n omt create secret generic omt-actor-tls --from-file=certs/ca.pem \
#     $(for f in certs/actor-*.pem certs/actor-*.key; do echo --from-file=$f; done)
# rather than committing keys; this file documents their shape and is what `kubectl apply` would need).
apiVersion: v1
kind: Secret
metadata:
  name: omt-learner-tls
  labels: {app.kubernetes.io/name: omt}
type: Opaque
stringData:
  ca.pem: "<certs/ca.pem>"
  learner.pem: "<certs/learner.pem>"
  learner.key: "<certs/learner.key>"
---
apiVersion: v1
kind: Secret
metadata:
  name: omt-actor-tls
  labels: {app.kubernetes.io/name: omt}
type: Opaque
stringData:
  ca.pem: "<certs/ca.pem>"
  actor-0.pem: "<certs/actor-0.pem>"
  actor-0.key: "<certs/actor-0.key>"
