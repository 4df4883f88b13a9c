# The omt config of the run, read by the learner and every actor (mounted at /etc/omt/config). The
# learner's Zenoh config comes from make-certs.sh and goes into the ConfigMap omt-zenoh (docs/cluster.md;
# each actor's is in its own Secret, omt-actor-<id>-tls):
#   kubectl -n omt create configmap omt-zenoh --from-file=certs/learner/learner-zenoh.json5
apiVersion: v1
kind: ConfigMap
metadata:
  name: omt-config
  labels: {app.kubernetes.io/name: omt}
data:
  run.toml: |
    preset = "quick"
    [run]
    id = "k8s-run"
    dir = "/runs"
    [env]
    dataset_dir = "/data/rooms"
    [actor]
    envs = 4
    threads = 1
    nice = 0
    [zenoh]
    connect_timeout_ms = 10000
