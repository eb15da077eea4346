# The learner: one replica with a volume for its run directory (metrics, checkpoints), so that a
# restarted pod resumes from its last checkpoint (--resume).
apiVersion: v1
kind: Service
metadata:
  name: learner
spec:
  selector:
    app.kubernetes.io/name: learner
  ports:
    - name: grpc
      port: 50051
      targetPort: 50051
    - name: metrics
      port: 9100
      targetPort: 9100
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
spec:
  serviceName: learner
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: learner
    spec:
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: learner
          image: mscv:latest
          args:
            - learner
            - --config=/etc/mscv/learner.toml
            - --env=Hopper-v5
            - --algo=mscv
            - --listen=0.0.0.0:50051
            - --run-dir=/var/lib/mscv/learner
            - --resume
            - --no-progress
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
              containerPort: 50051
            - name: metrics
              containerPort: 9100
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 30
            periodSeconds: 10
          volumeMounts:
            - name: config
              mountPath: /etc/mscv
              readOnly: true
            - name: state
              mountPath: /var/lib/mscv
      volumes:
        - name: config
          configMap:
            name: mscv-config
  volumeClaimTemplates:
    - metadata:
        name: state
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 1Gi
