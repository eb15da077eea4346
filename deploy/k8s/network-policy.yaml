# Who may open a connection to whom inside the namespace. Nothing is reachable unless a policy
# below lets it in: replay's GetBatch and sampling and the model trainer's RollBack are guarded
# by role tokens, but their reads (Stats, WatchModel, GetModel) and the cost of refusing a flood
# are not, so only the pods that call them get to them. Kubelet's probes come from the node,
# which NetworkPolicy always lets through. The metrics ports (9100-9102) are reached by nobody:
# no Prometheus is part of these manifests (deploy/README.md says how to let one in).
# Egress is left open: the processes only dial each other and DNS.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: default-deny-ingress
spec:
  podSelector: {}
  policyTypes:
    - Ingress
---
# replay: the learner (GetBatch), the model trainer (sampling) and the remote actors (Insert).
# The shared-memory actors are containers of replay's own pod and need no network.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: replay
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: replay
  policyTypes:
    - Ingress
  ingress:
    - from:
        - podSelector:
            matchExpressions:
              - key: app.kubernetes.io/name
                operator: In
                values: [learner, model-trainer, remote-actor]
      ports:
        - protocol: TCP
          port: 50052
---
# model trainer: only the learner follows its models and rolls it back.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: model-trainer
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: model-trainer
  policyTypes:
    - Ingress
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: learner
      ports:
        - protocol: TCP
          port: 50053
---
# learner: every process of the run follows its WatchPolicy (replay's pod holds the
# shared-memory actors too). Clients of Act, GetPolicy and Status are meant to go to the
# policy-server replicas, so they are not let in here: the learner's own Act shares the
# machine with training. To expose it anyway, add a rule for those clients' pods or
# addresses on 50051; PublishPolicy still needs the learner's token.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: learner
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: learner
  policyTypes:
    - Ingress
  ingress:
    - from:
        - podSelector:
            matchExpressions:
              - key: app.kubernetes.io/name
                operator: In
                values: [replay, model-trainer, remote-actor, policy-server]
      ports:
        - protocol: TCP
          port: 50051
---
# policy-server: the policy API for clients (Act, GetPolicy, WatchPolicy, Status), read-only
# (it refuses PublishPolicy), from anywhere the Service is reachable: in the cluster, or
# beyond it through whatever Ingress or LoadBalancer is put in front.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: policy-server
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: policy-server
  policyTypes:
    - Ingress
  ingress:
    - ports:
        - protocol: TCP
          port: 50061
