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
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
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
            # its credential on replay (GetBatch) and the model trainer (RollBack), and what its
            # own PublishPolicy accepts
            - name: MSCV_TOKEN_FILE
              value: /run/secrets/mscv/learner.token
            - name: NO_COLOR
              value: "1"
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9100
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "4"
              memory: 4Gi
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
          # a learner whose health says NOT_SERVING is restarted: it resumes from its last
          # checkpoint (--resume)
          livenessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 30
            periodSeconds: 10
            failureThreshold: 3
          volumeMounts:
            - name: config
              mountPath: /etc/mscv
              readOnly: true
            # the run directory (metrics, checkpoints, curves): everything it writes
            - name: state
              mountPath: /var/lib/mscv
            - name: credentials
              mountPath: /run/secrets/mscv
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: mscv-config
        - name: credentials
          secret:
            secretName: mscv-learner-token
            defaultMode: 0440
  volumeClaimTemplates:
    - metadata:
        name: state
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 1Gi
