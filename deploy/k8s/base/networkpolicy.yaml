# Who may open a connection to whom (mutual TLS and the authorization rules still decide
# every call; this keeps everybody else from reaching the port at all):
# - nothing reaches a pod of the namespace unless a policy below allows it;
# - the coordinator: actors, learners and operator pods (label skysep.io/operator: "true");
# - each company's learner: actors, the coordinator, and that company's operator pods only.
# Probes come from the kubelet on the node, which NetworkPolicies do not govern on common CNIs.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: default-deny-ingress
spec:
  podSelector: {}
  policyTypes: [Ingress]
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: coordinator-ingress
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/component: coordinator}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {app.kubernetes.io/component: actor}
        - podSelector:
            matchLabels: {app.kubernetes.io/component: learner}
        - podSelector:
            matchLabels: {skysep.io/operator: "true"}
      ports:
        - {port: 50050}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: learner-a-ingress
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/component: learner, skysep.io/company: A}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {app.kubernetes.io/component: actor}
        - podSelector:
            matchLabels: {app.kubernetes.io/component: coordinator}
        - podSelector:
            matchLabels: {skysep.io/operator: "true", skysep.io/company: A}
      ports:
        - {port: 50051}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: learner-b-ingress
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/component: learner, skysep.io/company: B}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {app.kubernetes.io/component: actor}
        - podSelector:
            matchLabels: {app.kubernetes.io/component: coordinator}
        - podSelector:
            matchLabels: {skysep.io/operator: "true", skysep.io/company: B}
      ports:
        - {port: 50051}
