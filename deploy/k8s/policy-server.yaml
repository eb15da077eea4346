# Serve-only replicas of the learner's policy (Act, GetPolicy, WatchPolicy, Status) behind one
# Service: stateless, so scale them with the load.
apiVersion: v1
kind: Service
metadata:
  name: policy-server
spec:
  selector:
    app.kubernetes.io/name: policy-server
  ports:
    - name: grpc
      port: 50061
      targetPort: 50061
    - name: metrics
      port: 9100
      targetPort: 9100
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: policy-server
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: policy-server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: policy-server
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # no credentials: it follows the learner's open WatchPolicy, refuses PublishPolicy, and
      # writes nothing
      containers:
        - name: policy-server
          image: mscv:latest
          args:
            - policy-server
            - --upstream=learner:50051
            - --listen=0.0.0.0:50061
            - --metrics-listen=0.0.0.0:9100
          env:
            - name: NO_COLOR
              value: "1"
          ports:
            - name: grpc
              containerPort: 50061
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
              cpu: "2"
              memory: 1Gi
          # nothing answers until the first policy arrives from the learner: the startup probe
          # gives that 10 minutes before liveness counts (a restart only follows again)
          startupProbe:
            grpc:
              port: 50061
            periodSeconds: 5
            failureThreshold: 120
          readinessProbe:
            grpc:
              port: 50061
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50061
            periodSeconds: 10
            failureThreshold: 3
