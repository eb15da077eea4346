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
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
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
            # its credential on replay (sampling), and what its own PublishModel accepts
            - name: MSCV_TOKEN_FILE
              value: /run/secrets/mscv/trainer.token
            # the learner's digest: RollBack is the learner's to call
            - name: MSCV_LEARNER_TOKEN_FILE
              value: /run/secrets/mscv/learner.sha256
            - name: NO_COLOR
              value: "1"
          ports:
            - name: grpc
              containerPort: 50053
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
          # NOT_SERVING until it has a model (after pretraining on the first batches)
          readinessProbe:
            grpc:
              port: 50053
            periodSeconds: 5
          # not the gRPC health: it says NOT_SERVING for all of pretraining, which waits on
          # replay filling and has no bound, and a restart would only begin it again. The
          # socket answers from the start while the process lives.
          livenessProbe:
            tcpSocket:
              port: 50053
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 3
          volumeMounts:
            - name: config
              mountPath: /etc/mscv
              readOnly: true
            # checkpoint_dir (/var/lib/mscv/model-trainer): everything it writes
            - name: state
              mountPath: /var/lib/mscv
            - name: credentials
              mountPath: /run/secrets/mscv
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: mscv-config
        - name: state
          emptyDir:
            sizeLimit: 1Gi
        # its own token and the learner's digest, nothing else of mscv-digests
        - name: credentials
          projected:
            defaultMode: 0440
            sources:
              - secret:
                  name: mscv-trainer-token
              - secret:
                  name: mscv-digests
                  items:
                    - key: learner.sha256
                      path: learner.sha256
