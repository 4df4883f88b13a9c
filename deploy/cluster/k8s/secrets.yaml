# The certificates, as Secrets (the keys shown are the files make-certs.sh writes into each holder's
# folder; fill them with
#   kubectl -n omt create secret generic omt-learner-tls --from-file=certs/learner/ca.pem \
#     --from-file=certs/learner/learner.pem --from-file=certs/learner/learner.key
#   kubectl -n omt create secret generic omt-actor-tls --from-file=certs/actor-0/ca.pem \
#     $(for d in certs/actor-*; do echo --from-file=$d/${d##*/}.pem --from-file=$d/${d##*/}.key; done)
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
