# Company C's learner: actors, the coordinator and C's operators only.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: learner-c-ingress
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/component: learner, skysep.io/company: C}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {app.kubernetes.io/component: actor}
        - podSelector:
            matchLabels: {app.kubernetes.io/component: coordinator}
        - podSelector:
            matchLabels: {skysep.io/operator: "true", skysep.io/company: C}
      ports:
        - {port: 50051}
