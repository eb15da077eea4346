# Actors on any node: they send their segments to replay over gRPC (Insert, with the actor token)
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
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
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
            # the actor token: Insert under the ids actor.tokens grants it, nothing else
            - name: MSCV_TOKEN_FILE
              value: /run/secrets/mscv/actor.token
            - name: NO_COLOR
              value: "1"
          ports:
            - name: metrics
              containerPort: 9100
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
            limits:
              cpu: "1"
              memory: 1Gi
          # no gRPC server to ask and no Service routes to it, so no readiness; liveness asks
          # its metrics endpoint, which answers while the process and its runtime do
          livenessProbe:
            httpGet:
              path: /metrics
              port: 9100
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 3
          volumeMounts:
            - name: config
              mountPath: /etc/mscv
              readOnly: true
            # its working directory: MuJoCo appends its warnings to MUJOCO_LOG.TXT there
            - name: work
              mountPath: /var/lib/mscv
            - name: credentials
              mountPath: /run/secrets/mscv
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: mscv-config
        - name: work
          emptyDir:
            sizeLimit: 64Mi
        - name: credentials
          secret:
            secretName: mscv-actor-token
            defaultMode: 0440
