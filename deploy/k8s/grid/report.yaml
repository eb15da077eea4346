# The table, once every index of job/table1 has completed: `kubectl apply -f
# deploy/k8s/grid/report.yaml`, then `kubectl -n mscv-grid logs job/table1-report` prints it and
# table1.md and the curves land on the claim beside the runs. Not in the kustomization: it
# runs after the grid, not with it. Its arguments must be the grid Job's, with --report-only
# (tests/k8s.rs checks they are).
apiVersion: batch/v1
kind: Job
metadata:
  name: table1-report
  namespace: mscv-grid
spec:
  backoffLimit: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: table1-report
    spec:
      restartPolicy: Never
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: table1
          image: mscv:latest
          args:
            - table1
            - --out=/var/lib/mscv
            - --tasks=Swimmer-v5,Reacher-v5,Hopper-v5,Walker2d-v5
            - --algos=mscv,mscv-paper,trpo
            - --seeds=0,1,2
            - --report-only
          env:
            - name: NO_COLOR
              value: "1"
          volumeMounts:
            - name: runs
              mountPath: /var/lib/mscv
      volumes:
        - name: runs
          persistentVolumeClaim:
            claimName: runs
