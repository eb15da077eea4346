# The cluster on Kubernetes: `kubectl apply -k deploy/k8s`, after making the credentials once:
#
#   scripts/make-credentials.sh deploy/k8s/secrets --actor-ids 0-1000999
#
# (git-ignored). The actor ids cover the shared-memory actors in replay's pod (0, 1) and the
# remote actors' ids (1000 and up, remote-actors.yaml); the script's default, 0-999, would leave
# every remote actor refused.
# Checked statically by tests/k8s.rs and tests/k8s_security.rs (fields, names and selectors,
# images and ports against docker-compose.yml, the restricted Pod Security profile, which
# container may mount which credential, the NetworkPolicy); not run on a live cluster here.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: mscv
labels:
  - pairs:
      app.kubernetes.io/part-of: mscv
resources:
  - namespace.yaml
  - config.yaml
  - network-policy.yaml
  - learner.yaml
  - replay.yaml
  - model-trainer.yaml
  - remote-actors.yaml
  - policy-server.yaml
# One Secret per role, so that a pod can be given one role's files and nothing else. The servers
# hold digests (sha256:<hex>) of the tokens they check, not the tokens: a replay or model trainer
# that leaks its files leaks nothing a caller could present. No read token: the policy-server
# cannot present one to the learner yet, so the reads (Act, WatchPolicy, Status) stay open and
# the NetworkPolicy decides who reaches them.
secretGenerator:
  - name: mscv-learner-token
    files:
      - secrets/learner.token
  - name: mscv-trainer-token
    files:
      - secrets/trainer.token
  - name: mscv-actor-token
    files:
      - secrets/actor.token
  - name: mscv-digests
    files:
      - secrets/learner.sha256
      - secrets/trainer.sha256
      - secrets/actor.tokens
generatorOptions:
  disableNameSuffixHash: true
images:
  - name: mscv
    newTag: latest
