# Company B's learner: its own StatefulSet, its own checkpoint volume, its own identity.
# Nothing but actors and the coordinator may reach it (networkpolicy.yaml).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner-b
  labels: {app.kubernetes.io/name: learner-b, app.kubernetes.io/component: learner, skysep.io/company: B}
spec:
  serviceName: learner-b
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: learner-b}
  template:
    metadata:
      labels: {app.kubernetes.io/name: learner-b, app.kubernetes.io/component: learner, skysep.io/company: B}
    spec:
      automountServiceAccountToken: false
      securityContext: {runAsNonRoot: true, runAsUser: 65532, fsGroup: 65532}
      containers:
        - name: learner
          image: skysep/learner
          args: ["--tls-dir", "/tls", "--fleet", "B", "--config", "Y",
                 "--listen", "0.0.0.0:50051", "--health-listen", "0.0.0.0:50061",
                 "--advertise", "https://learner-b-0.learner-b:50051",
                 "--coordinator", "https://coordinator:50050",
                 "--checkpoint", "/data/B.safetensors", "--metrics-listen", "0.0.0.0:9091",
                 "--log-format", "json"]
          # The gpu overlay sets cuda.
          env:
            - {name: SKYSEP_DEVICE, value: cpu}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: health, containerPort: 50061}
            - {name: metrics, containerPort: 9091}
          readinessProbe:
            grpc: {port: 50061}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50061}
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}
          securityContext: {allowPrivilegeEscalation: false, readOnlyRootFilesystem: true}
          volumeMounts:
            - {name: tls, mountPath: /tls, readOnly: true}
            - {name: checkpoints, mountPath: /data}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: tls
          secret: {secretName: skysep-tls-learner-b, defaultMode: 0440}
        - name: tmp
          emptyDir: {}
  volumeClaimTemplates:
    - metadata:
        name: checkpoints
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 1Gi}
---
# Headless: the pod's stable name learner-b-0.learner-b is what it advertises.
apiVersion: v1
kind: Service
metadata:
  name: learner-b
  labels: {app.kubernetes.io/name: learner-b}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: learner-b}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
