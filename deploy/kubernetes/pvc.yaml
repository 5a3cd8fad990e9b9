# Shared volume for the input meshes (/data/shapes) and the Zarr store (/data/run.zarr):
# the driver and every worker mount it, so it must be ReadWriteMany (NFS, CephFS, EFS,
# Azure Files, Filestore, ...).  Set storageClassName to such a class of your cluster.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: fmapflow-data
  labels: {app.kubernetes.io/part-of: fmapflow}
spec:
  accessModes: [ReadWriteMany]
  # storageClassName: nfs-client
  resources:
    requests:
      storage: 100Gi
