# The driver: `fmapflow run` against the in-cluster scheduler, the Service
# fmapflow-scheduler of daskcluster.yaml (or of legacy/scheduler.yaml).  Rerunning resumes
# from the store, so a failed pod is simply retried (backoffLimit); to run again after a
# change,
#   kubectl delete job fmapflow-run && kubectl apply -f driver-job.yaml
apiVersion: batch/v1
kind: Job
metadata:
  name: fmapflow-run
  labels: {app.kubernetes.io/name: fmapflow-run, app.kubernetes.io/part-of: fmapflow}
spec:
  backoffLimit: 6
  template:
    metadata:
      labels: {app.kubernetes.io/name: fmapflow-run, app.kubernetes.io/part-of: fmapflow}
    spec:
      restartPolicy: OnFailure
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: driver
          image: fmapflow:latest
          command: [fmapflow, run, --input, /data/shapes, --store, /data/run.zarr,
                    --scheduler, "tcp://fmapflow-scheduler:8786"]
          env:
            - {name: OMP_NUM_THREADS, value: "1"}
            - {name: OPENBLAS_NUM_THREADS, value: "1"}
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {memory: 4Gi}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: fmapflow-data}
