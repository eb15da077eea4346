# Replay, with the shared-memory actors as containers of its pod: they share the pod's IPC
# namespace and a memory-backed /dev/shm (iceoryx2's segments) and /tmp/iceoryx2 (its node and
# service files), and run as the same UID, which iceoryx2 needs to open each other's segments.
# Each container mounts only its own credentials: replay the digests it checks callers with,
# the actors their actor token.
apiVersion: v1
kind: Service
metadata:
  name: replay
spec:
  selector:
    app.kubernetes.io/name: replay
  ports:
    - name: grpc
      port: 50052
      targetPort: 50052
    - name: metrics
      port: 9100
      targetPort: 9100
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: replay
spec:
  replicas: 1
  # one replay at a time: two would each take a share of the actors' segments
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: replay
  template:
    metadata:
      labels:
        app.kubernetes.io/name: replay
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
        - name: replay
          image: mscv:latest
          args:
            - replay
            - --config=/etc/mscv/replay.toml
            - --env=Hopper-v5
            - --metrics-listen=0.0.0.0:9100
          env:
            # digests only: replay checks the learner (GetBatch, sampling), the model trainer
            # (sampling) and the actors (Insert, under their ids) but calls nobody with a role
            - name: MSCV_LEARNER_TOKEN_FILE
              value: /run/secrets/mscv/learner.sha256
            - name: MSCV_TRAINER_TOKEN_FILE
              value: /run/secrets/mscv/trainer.sha256
            - name: MSCV_ACTOR_TOKENS_FILE
              value: /run/secrets/mscv/actor.tokens
            - name: NO_COLOR
              value: "1"
          ports:
            - name: grpc
              containerPort: 50052
            - name: metrics
              containerPort: 9100
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          # capacity_steps (200000) of Hopper's steps are tens of MB; the rest is headroom for
          # sampling answers and segments waiting for their version
          resources:
            requests:
              cpu: 500m
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 2Gi
          readinessProbe:
            grpc:
              port: 50052
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50052
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 3
          volumeMounts:
            - name: config
              mountPath: /etc/mscv
              readOnly: true
            # iceoryx2's segments and its node and service files: all it writes
            - name: dshm
              mountPath: /dev/shm
            - name: iceoryx2
              mountPath: /tmp/iceoryx2
            - name: replay-credentials
              mountPath: /run/secrets/mscv
              readOnly: true
        - name: actor-0
          image: mscv:latest
          args:
            - actor
            - --config=/etc/mscv/actor.toml
            - --env=Hopper-v5
            - --actor-id=0
            - --metrics-listen=0.0.0.0:9101
          env:
            - name: MSCV_TOKEN_FILE
              value: /run/secrets/mscv/actor.token
            - name: NO_COLOR
              value: "1"
          ports:
            - name: metrics-a0
              containerPort: 9101
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          # the limit also bounds the shared-memory segments it publishes into, which are
          # charged to the process that writes them
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
            limits:
              cpu: "1"
              memory: 1Gi
          # no readiness: the pod is ready when all its containers are, and an actor that is
          # not yet stepping must not take replay out of its Service. Liveness asks its metrics
          # endpoint (no gRPC server).
          livenessProbe:
            httpGet:
              path: /metrics
              port: 9101
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 3
          volumeMounts:
            - name: config
              mountPath: /etc/mscv
              readOnly: true
            - name: dshm
              mountPath: /dev/shm
            - name: iceoryx2
              mountPath: /tmp/iceoryx2
            # the working directory: MuJoCo appends its warnings to MUJOCO_LOG.TXT there
            - name: actor-work
              mountPath: /var/lib/mscv
            # the actor token only; replay's digests are another volume
            - name: actor-credentials
              mountPath: /run/secrets/mscv
              readOnly: true
        - name: actor-1
          image: mscv:latest
          args:
            - actor
            - --config=/etc/mscv/actor.toml
            - --env=Hopper-v5
            - --actor-id=1
            - --metrics-listen=0.0.0.0:9102
          env:
            - name: MSCV_TOKEN_FILE
              value: /run/secrets/mscv/actor.token
            - name: NO_COLOR
              value: "1"
          ports:
            - name: metrics-a1
              containerPort: 9102
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          # the limit also bounds the shared-memory segments it publishes into, which are
          # charged to the process that writes them
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
            limits:
              cpu: "1"
              memory: 1Gi
          # no readiness: the pod is ready when all its containers are, and an actor that is
          # not yet stepping must not take replay out of its Service. Liveness asks its metrics
          # endpoint (no gRPC server).
          livenessProbe:
            httpGet:
              path: /metrics
              port: 9102
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 3
          volumeMounts:
            - name: config
              mountPath: /etc/mscv
              readOnly: true
            - name: dshm
              mountPath: /dev/shm
            - name: iceoryx2
              mountPath: /tmp/iceoryx2
            # the working directory: MuJoCo appends its warnings to MUJOCO_LOG.TXT there
            - name: actor-work
              mountPath: /var/lib/mscv
            # the actor token only; replay's digests are another volume
            - name: actor-credentials
              mountPath: /run/secrets/mscv
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: mscv-config
        - name: dshm
          emptyDir:
            medium: Memory
            sizeLimit: 1Gi
        - name: iceoryx2
          emptyDir:
            sizeLimit: 64Mi
        - name: actor-work
          emptyDir:
            sizeLimit: 64Mi
        - name: replay-credentials
          secret:
            secretName: mscv-digests
            defaultMode: 0440
        - name: actor-credentials
          secret:
            secretName: mscv-actor-token
            defaultMode: 0440
