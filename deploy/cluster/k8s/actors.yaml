# The actors: an Indexed Job, one pod per actor; JOB_COMPLETION_INDEX (set by Kubernetes) is the actor
# id that actor.sh reads, and picks the certificate actor-<index> (make-certs.sh --actors N). Actors
# run until the learner's frame budget is spent and are then deleted with the Job (they hold no
# state). The rooms (env.dataset_dir) come from a read-only volume that every pod mounts.
apiVersion: batch/v1
kind: Job
metadata:
  name: omt-actors
  labels: {app.kubernetes.io/name: omt, app.kubernetes.io/component: actor}
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimitPerIndex: 100
  template:
    metadata:
      labels: {app.kubernetes.io/name: omt, app.kubernetes.io/component: actor}
    spec:
      restartPolicy: OnFailure
      containers:
        - name: actor
          image: omt:latest
          command: ["/opt/omt/deploy/cluster/actor.sh"]
          env:
            - {name: OMT_CONFIG, value: /etc/omt/config/run.toml}
            - {name: OMT_CONNECT, value: "tls/omt-learner:7447"}
            - {name: OMT_CERTS, value: /etc/omt/certs}
            - {name: OMT_ZENOH_DIR, value: /etc/omt/zenoh}
            - {name: OMT_ACTORS, value: "1"}
            - {name: OMT_BIN, value: /opt/omt/target/release}
          resources:
            requests: {cpu: "1", memory: 1Gi}
          volumeMounts:
            - {name: config, mountPath: /etc/omt/config, readOnly: true}
            - {name: zenoh, mountPath: /etc/omt/zenoh, readOnly: true}
            - {name: certs, mountPath: /etc/omt/certs, readOnly: true}
            - {name: rooms, mountPath: /data/rooms, readOnly: true}
      volumes:
        - name: config
          configMap: {name: omt-config}
        - name: zenoh
          configMap: {name: omt-zenoh}
        - name: certs
          secret: {secretName: omt-actor-tls, defaultMode: 0400}
        - name: rooms
          persistentVolumeClaim: {claimName: omt-rooms, readOnly: true}
