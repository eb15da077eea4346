# The cluster on Kubernetes: `kubectl apply -k deploy/k8s` (after making token.env, below).
# Checked statically by tests/k8s.rs (parses, required fields, names and selectors, images
# and ports against docker-compose.yml); not run on a live cluster here (see README.md).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: mscv
labels:
  - pairs:
      app.kubernetes.io/part-of: mscv
resources:
  - namespace.yaml
  - config.yaml
  - learner.yaml
  - replay.yaml
  - model-trainer.yaml
  - remote-actors.yaml
  - policy-server.yaml
# The bearer token every service requires for PublishPolicy, Insert, PublishModel and RollBack. Make it
# once, outside git: echo "token=$(openssl rand -hex 24)" > deploy/k8s/token.env
secretGenerator:
  - name: mscv-token
    envs:
      - token.env
generatorOptions:
  disableNameSuffixHash: true
images:
  - name: mscv
    newTag: latest
