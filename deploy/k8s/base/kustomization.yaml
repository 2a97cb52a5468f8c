# skysep on Kubernetes (docs/deploy.md#kubernetes): a coordinator, one learner StatefulSet per
# company, scalable actors, all over mutual TLS with certificates in Secrets
# (deploy/k8s/secrets.sh makes them from `skysep pki dev`). Use an overlay: cpu or gpu.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: skysep
labels:
  - pairs:
      app.kubernetes.io/part-of: skysep
    includeSelectors: false
resources:
  - namespace.yaml
  - coordinator.yaml
  - learner-a.yaml
  - learner-b.yaml
  - actor.yaml
  - actor-hpa.yaml
  - networkpolicy.yaml
configMapGenerator:
  - name: campaign
    files:
      - campaign.toml
images:
  - name: skysep/coordinator
    newTag: dev
  - name: skysep/learner
    newTag: dev
  - name: skysep/actor
    newTag: dev
