# Rollout workers: stateless, scaled by replicas (or actor-hpa.yaml). Every pod holds the one
# pool certificate `actor/pool` and opens its session as pool/<pod name> (--instance
# hostname), so sessions stay distinct and all share the pool's rights (docs/security.md).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
  labels: {app.kubernetes.io/name: actor, app.kubernetes.io/component: actor}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: actor}
  template:
    metadata:
      labels: {app.kubernetes.io/name: actor, app.kubernetes.io/component: actor}
    spec:
      automountServiceAccountToken: false
      securityContext: {runAsNonRoot: true, runAsUser: 65532, fsGroup: 65532}
      containers:
        - name: actor
          image: skysep/actor
          # Slots = the CPU limit: one episode per core.
          args: ["--tls-dir", "/tls", "--coordinator", "https://coordinator:50050",
                 "--instance", "hostname", "--slots", "2", "--stay",
                 "--metrics-listen", "0.0.0.0:9090", "--log-format", "json"]
          ports:
            - {name: metrics, containerPort: 9090}
          # An actor serves no gRPC; its metrics endpoint answers while the process lives.
          readinessProbe:
            httpGet: {path: /metrics, port: metrics}
            periodSeconds: 10
          livenessProbe:
            httpGet: {path: /metrics, port: metrics}
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: "2", memory: 256Mi}
            limits: {cpu: "2", memory: 1Gi}
          securityContext: {allowPrivilegeEscalation: false, readOnlyRootFilesystem: true}
          volumeMounts:
            - {name: tls, mountPath: /tls, readOnly: true}
      volumes:
        - name: tls
          secret: {secretName: skysep-tls-actor-pool, defaultMode: 0440}
