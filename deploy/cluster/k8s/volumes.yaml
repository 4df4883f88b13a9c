# The two volumes: the rooms of env.dataset_dir (built once with omt-sim build and copied in; read-only,
# mounted by every actor pod) and the learner's run folders (checkpoints, metrics).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: omt-rooms
  labels: {app.kubernetes.io/name: omt}
spec:
  accessModes: [ReadOnlyMany]
  resources:
    requests: {storage: 20Gi}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: omt-runs
  labels: {app.kubernetes.io/name: omt}
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 20Gi}
