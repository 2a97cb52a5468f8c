# The coordinator: pairs companies per episode, leases episodes to actors, journals reports.
# One replica (the journal is its state); Recreate so two never write one journal.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: coordinator
  labels: {app.kubernetes.io/name: coordinator, app.kubernetes.io/component: coordinator}
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: coordinator}
  template:
    metadata:
      labels: {app.kubernetes.io/name: coordinator, app.kubernetes.io/component: coordinator}
    spec:
      automountServiceAccountToken: false
      securityContext: {runAsNonRoot: true, runAsUser: 65532, fsGroup: 65532}
      containers:
        - name: coordinator
          image: skysep/coordinator
          args: ["--tls-dir", "/tls", "--campaign", "/config/campaign.toml",
                 "--listen", "0.0.0.0:50050", "--health-listen", "0.0.0.0:50060",
                 "--metrics-listen", "0.0.0.0:9090", "--out", "/data", "--stay",
                 "--log-format", "json"]
          ports:
            - {name: grpc, containerPort: 50050}
            - {name: health, containerPort: 50060}
            - {name: metrics, containerPort: 9090}
          # Native gRPC probes on the plaintext health-only port (they cannot present a
          # client certificate); the TLS port stays mutual-TLS only.
          readinessProbe:
            grpc: {port: 50060}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50060}
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: 250m, memory: 128Mi}
            limits: {cpu: "1", memory: 1Gi}
          securityContext: {allowPrivilegeEscalation: false, readOnlyRootFilesystem: true}
          volumeMounts:
            - {name: tls, mountPath: /tls, readOnly: true}
            - {name: campaign, mountPath: /config, readOnly: true}
            - {name: journal, mountPath: /data}
      volumes:
        - name: tls
          secret: {secretName: skysep-tls-coordinator, defaultMode: 0440}
        - name: campaign
          configMap: {name: campaign}
        - name: journal
          persistentVolumeClaim: {claimName: coordinator-journal}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: coordinator-journal
  labels: {app.kubernetes.io/name: coordinator}
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 1Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: coordinator
  labels: {app.kubernetes.io/name: coordinator}
spec:
  selector: {app.kubernetes.io/name: coordinator}
  ports:
    - {name: grpc, port: 50050, targetPort: grpc}
    - {name: metrics, port: 9090, targetPort: metrics}
