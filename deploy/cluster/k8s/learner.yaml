# The learner: one replica (a second learner of the same run id would be fenced off by the actors, but
# would still compete for the run folder), a Zenoh router listening on 7447 with TLS client
# certificates. Its run folder is a persistent volume, so a restarted pod resumes from the last
# checkpoint (learner.sh adds --resume when one exists). The Secret omt-learner-tls holds ca.pem,
# learner.pem and learner.key from make-certs.sh --learner-host omt-learner,omt-learner.omt.svc,...
apiVersion: apps/v1
kind: Deployment
metadata:
  name: omt-learner
  labels: {app.kubernetes.io/name: omt, app.kubernetes.io/component: learner}
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: omt, app.kubernetes.io/component: learner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: omt, app.kubernetes.io/component: learner}
    spec:
      terminationGracePeriodSeconds: 120
      containers:
        - name: learner
          image: omt:latest
          command: ["/opt/omt/deploy/cluster/learner.sh"]
          env:
            - {name: OMT_CONFIG, value: /etc/omt/config/run.toml}
            - {name: OMT_RUN_DIR, value: /runs/k8s-run}
            - {name: OMT_CERTS, value: /etc/omt/certs}
            - {name: OMT_ZENOH_DIR, value: /etc/omt/zenoh}
            - {name: OMT_LISTEN, value: "tls/0.0.0.0:7447"}
            - {name: OMT_BIN, value: /opt/omt/target/release}
          ports:
            - {name: zenoh, containerPort: 7447, protocol: TCP}
          resources:
            requests: {cpu: "2", memory: 4Gi}
          volumeMounts:
            - {name: config, mountPath: /etc/omt/config, readOnly: true}
            - {name: zenoh, mountPath: /etc/omt/zenoh, readOnly: true}
            - {name: certs, mountPath: /etc/omt/certs, readOnly: true}
            - {name: runs, mountPath: /runs}
      volumes:
        - name: config
          configMap: {name: omt-config}
        - name: zenoh
          configMap: {name: omt-zenoh, items: [{key: learner-zenoh.json5, path: learner-zenoh.json5}]}
        - name: certs
          secret: {secretName: omt-learner-tls, defaultMode: 0400}
        - name: runs
          persistentVolumeClaim: {claimName: omt-runs}
---
apiVersion: v1
kind: Service
metadata:
  name: omt-learner
  labels: {app.kubernetes.io/name: omt, app.kubernetes.io/component: learner}
spec:
  selector: {app.kubernetes.io/name: omt, app.kubernetes.io/component: learner}
  ports:
    - {name: zenoh, port: 7447, targetPort: zenoh, protocol: TCP}
