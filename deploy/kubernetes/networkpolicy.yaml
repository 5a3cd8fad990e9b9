# Only the pods of the two operator clusters (daskcluster.yaml: fmapflow, daskjob.yaml:
# fmapflow-job; the operator labels their scheduler, workers and job pod), the driver Job
# (driver-job.yaml) and the operator itself (it asks the scheduler to retire workers when
# scaling down; change the namespace if you installed it elsewhere) may reach the
# schedulers.  Enforced when the cluster's network plugin supports NetworkPolicy.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: fmapflow-scheduler
  labels: {app.kubernetes.io/part-of: fmapflow}
spec:
  podSelector:
    matchLabels: {dask.org/component: scheduler}
    matchExpressions:
      - {key: dask.org/cluster-name, operator: In, values: [fmapflow, fmapflow-job]}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchExpressions:
              - {key: dask.org/cluster-name, operator: In, values: [fmapflow, fmapflow-job]}
        - podSelector:
            matchLabels: {app.kubernetes.io/part-of: fmapflow}
        - namespaceSelector:
            matchLabels: {kubernetes.io/metadata.name: dask-operator}
