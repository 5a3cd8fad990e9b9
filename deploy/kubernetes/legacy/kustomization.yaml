# Without the Dask Operator: the hand-written scheduler (Deployment + Service +
# NetworkPolicy) and workers (Deployment).  The volume and the driver are shared with the
# operator set-up one folder up:
#   kubectl apply -f ../pvc.yaml && kubectl apply -k . && kubectl apply -f ../driver-job.yaml
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources: [scheduler.yaml, worker.yaml]
images:
  - name: fmapflow
    newName: fmapflow
    newTag: latest
