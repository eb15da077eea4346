# The Pod Security admission controller refuses any pod in the namespace that does not meet the
# `restricted` profile, so a later edit cannot quietly loosen a pod (tests/k8s_security.rs checks
# the same fields offline). `warn` and `audit` make kubectl and the audit log say why.
apiVersion: v1
kind: Namespace
metadata:
  name: mscv
  labels:
    pod-security.kubernetes.io/enforce: restricted
    pod-security.kubernetes.io/enforce-version: latest
    pod-security.kubernetes.io/warn: restricted
    pod-security.kubernetes.io/warn-version: latest
    pod-security.kubernetes.io/audit: restricted
    pod-security.kubernetes.io/audit-version: latest
