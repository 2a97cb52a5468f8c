# Adding a company (docs/deploy.md#adding-a-company): its learner StatefulSet and Service,
# its NetworkPolicy, its certificate Secret (skysep-tls-learner-c, from
# `deploy/k8s/secrets.sh --companies A,B,C`) and a campaign that names it. Nothing of A's or
# B's changes.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: skysep
resources:
  - ../cpu
  - learner-c.yaml
  - learner-c-networkpolicy.yaml
configMapGenerator:
  - name: campaign
    behavior: replace
    files:
      - campaign.toml
