# Actors on any node: they send their segments to replay over gRPC (Insert, with the token)
# instead of shared memory, and follow the learner's WatchPolicy. Scale with
# `kubectl -n mscv scale deployment remote-actor --replicas=N`. Each takes its actor id from a
# checksum of its pod name (ids 1000 and up; the shared-memory actors in replay's pod are 0
# and 1), so that replicas differ.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: remote-actor
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: remote-actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: remote-actor
    spec:
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: actor
          image: mscv:latest
          command:
            - sh
            - -c
            - exec actor --actor-id $(( $(cksum /etc/hostname | cut -d' ' -f1) % 1000000 + 1000 )) "$@"
            - actor
          args:
            - --config=/etc/mscv/actor.toml
            - --env=Hopper-v5
            - --transport=grpc
            - --replay-addr=replay:50052
            - --metrics-listen=0.0.0.0:9100
          env:
            - name: MSCV_TOKEN
              valueFrom:
                secretKeyRef:
                  name: mscv-token
                  key: token
            - name: NO_COLOR
              value: "1"
          ports:
            - name: metrics
              containerPort: 9100
          volumeMounts:
            - name: config
              mountPath: /etc/mscv
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: mscv-config
