# The grid's output folder (`table1 --out`), shared by every run's pod: ReadWriteMany, so that
# pods on different nodes write their run directories into one filesystem. Set
# storageClassName to a class that offers it (NFS, CephFS, EFS, Azure Files, Filestore, ...);
# the cluster's default class often offers only ReadWriteOnce.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: runs
spec:
  accessModes: ["ReadWriteMany"]
  # storageClassName: nfs-client
  resources:
    requests:
      storage: 20Gi
