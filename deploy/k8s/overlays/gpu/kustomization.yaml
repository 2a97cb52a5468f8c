# Learners on GPU nodes (one nvidia.com/gpu each, NVIDIA device plugin assumed), actors and
# the coordinator on CPU nodes. The learner image carries the CUDA wheel's libraries; the
# node provides the driver.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - path: learner-gpu.yaml
    target: {kind: StatefulSet, labelSelector: "app.kubernetes.io/component=learner"}
