# The model trainer (MSCV): fits the dynamics model and the off-policy value function from
# replay. Its checkpoints live in an emptyDir: a restarted container resumes from them, a
# rescheduled pod pretrains again (the learner's checkpoints are what must survive).
apiVersion: v1
kind: Service
metadata:
  name: model-trainer
spec:
  selector:
    app.kubernetes.io/name: model-trainer
  ports:
    - name: grpc
      port: 50053
      targetPort: 50053
    - name: metrics
      port: 9100
      targetPort: 9100
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: model-trainer
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: model-trainer
  template:
    metadata:
      labels:
        app.kubernetes.io/name: model-trainer
    spec:
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: model-trainer
          image: mscv:latest
          args:
            - model-trainer
            - --config=/etc/mscv/model-trainer.toml
            - --learner-config=/etc/mscv/learner.toml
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
              containerPort: 50053
            - name: metrics
              containerPort: 9100
          # NOT_SERVING until it has a model (after pretraining on the first batches)
          readinessProbe:
            grpc:
              port: 50053
            periodSeconds: 5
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
        - name: state
          emptyDir: {}
