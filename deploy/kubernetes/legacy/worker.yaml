# Dask workers: each pod runs 2 single-threaded worker processes of 2 GiB; scale with
#   kubectl scale deployment/fmapflow-worker --replicas=N
apiVersion: apps/v1
kind: Deployment
metadata:
  name: fmapflow-worker
  labels: {app.kubernetes.io/name: fmapflow-worker, app.kubernetes.io/part-of: fmapflow}
spec:
  replicas: 4
  selector:
    matchLabels: {app.kubernetes.io/name: fmapflow-worker}
  template:
    metadata:
      labels: {app.kubernetes.io/name: fmapflow-worker, app.kubernetes.io/part-of: fmapflow}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: worker
          image: fmapflow:latest
          command: [dask, worker, "tcp://fmapflow-scheduler:8786", --nthreads, "1",
                    --nworkers, "2", --memory-limit, 2GiB, --local-directory, /tmp/dask,
                    --no-dashboard]
          env:
            - {name: OMP_NUM_THREADS, value: "1"}
            - {name: OPENBLAS_NUM_THREADS, value: "1"}
            - {name: MKL_NUM_THREADS, value: "1"}
          resources:
            requests: {cpu: "2", memory: 4608Mi}
            limits: {memory: 5Gi}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          volumeMounts:
            - {name: data, mountPath: /data}
            - {name: scratch, mountPath: /tmp}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: fmapflow-data}
        - name: scratch
          emptyDir: {}
