# Everything on CPU nodes: learners train with as many libtorch threads as their CPU limit.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
