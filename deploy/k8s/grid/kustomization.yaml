# A table1 grid as one Kubernetes Indexed Job, one pod per run, every run directory on one
# ReadWriteMany volume: `kubectl apply -k deploy/k8s/grid`. Its own namespace (mscv-grid), not
# part of the cluster's kustomization (deploy/k8s). Checked statically by tests/k8s.rs (parses,
# the Job's required fields, completions against `table1 --list` of its arguments, the image,
# the claim); not run on a live cluster here (see deploy/README.md).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: mscv-grid
labels:
  - pairs:
      app.kubernetes.io/part-of: mscv-grid
resources:
  - namespace.yaml
  - runs.yaml
  - job.yaml
images:
  - name: mscv
    newTag: latest
