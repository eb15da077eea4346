# The grid: pod i runs `table1 --index i` (from JOB_COMPLETION_INDEX, which an Indexed Job sets,
# 0-based). completions must equal the grid's size: `table1 --list ARGS | wc -l` for the
# arguments below (the default grid, 4 tasks x 3 rows x 3 seeds = 36). parallelism: runs at
# a time. A failed pod is replaced with the same index and resumes from its checkpoint on the
# volume; a finished run is skipped. When every index has completed, assemble the table from
# the volume with the same arguments: table1 --report-only --out=/var/lib/mscv ARGS
# (report.yaml here).
apiVersion: batch/v1
kind: Job
metadata:
  name: table1
spec:
  completionMode: Indexed
  completions: 36
  parallelism: 4
  # retries per index (Kubernetes 1.29+; older servers drop the field and fall back to
  # backoffLimit for the whole Job)
  backoffLimitPerIndex: 3
  template:
    metadata:
      labels:
        app.kubernetes.io/name: table1
    spec:
      # backoffLimitPerIndex needs Never: a failed run gets a new pod, same index
      restartPolicy: Never
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      # the learner checkpoints at its next iteration boundary after SIGTERM (Walker's
      # iterations are the longest)
      terminationGracePeriodSeconds: 120
      containers:
        - name: table1
          image: mscv:latest
          args:
            - table1
            - --out=/var/lib/mscv
            - --tasks=Swimmer-v5,Reacher-v5,Hopper-v5,Walker2d-v5
            - --algos=mscv,mscv-paper,trpo
            - --seeds=0,1,2
          env:
            - name: NO_COLOR
              value: "1"
          resources:
            # a run steps its environments on one thread and updates on another; a Walker2d
            # MSCV run peaked at 0.46 GB in its first iterations here (its buffers grow to
            # their capacity later)
            requests:
              cpu: "2"
              memory: 2Gi
          volumeMounts:
            - name: runs
              mountPath: /var/lib/mscv
      volumes:
        - name: runs
          persistentVolumeClaim:
            claimName: runs
