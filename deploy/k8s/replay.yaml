# Replay, with the shared-memory actors as containers of its pod: they share the pod's IPC
# namespace and a memory-backed /dev/shm (iceoryx2's segments) and /tmp/iceoryx2 (its node and
# service files), and run as the same UID, which iceoryx2 needs to open each other's segments.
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
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: replay
          image: mscv:latest
          args:
            - replay
            - --config=/etc/mscv/replay.toml
            - --env=Hopper-v5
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
            - name: grpc
              containerPort: 50052
            - name: metrics
              containerPort: 9100
          readinessProbe:
            grpc:
              port: 50052
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50052
            initialDelaySeconds: 10
            periodSeconds: 10
          volumeMounts:
            - name: config
              mountPath: /etc/mscv
              readOnly: true
            - name: dshm
              mountPath: /dev/shm
            - name: iceoryx2
              mountPath: /tmp/iceoryx2
        - name: actor-0
          image: mscv:latest
          args:
            - actor
            - --config=/etc/mscv/actor.toml
            - --env=Hopper-v5
            - --actor-id=0
            - --metrics-listen=0.0.0.0:9101
          env:
            - name: MSCV_TOKEN
              valueFrom:
                secretKeyRef:
                  name: mscv-token
                  key: token
            - name: NO_COLOR
              value: "1"
          ports:
            - name: metrics-a0
              containerPort: 9101
          volumeMounts:
            - name: config
              mountPath: /etc/mscv
              readOnly: true
            - name: dshm
              mountPath: /dev/shm
            - name: iceoryx2
              mountPath: /tmp/iceoryx2
        - name: actor-1
          image: mscv:latest
          args:
            - actor
            - --config=/etc/mscv/actor.toml
            - --env=Hopper-v5
            - --actor-id=1
            - --metrics-listen=0.0.0.0:9102
          env:
            - name: MSCV_TOKEN
              valueFrom:
                secretKeyRef:
                  name: mscv-token
                  key: token
            - name: NO_COLOR
              value: "1"
          ports:
            - name: metrics-a1
              containerPort: 9102
          volumeMounts:
            - name: config
              mountPath: /etc/mscv
              readOnly: true
            - name: dshm
              mountPath: /dev/shm
            - name: iceoryx2
              mountPath: /tmp/iceoryx2
      volumes:
        - name: config
          configMap:
            name: mscv-config
        - name: dshm
          emptyDir:
            medium: Memory
            sizeLimit: 1Gi
        - name: iceoryx2
          emptyDir: {}
