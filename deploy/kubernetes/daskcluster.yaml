# A long-lived Dask cluster run by the Dask Operator (install it once per Kubernetes cluster:
#   helm install --repo https://helm.dask.org --create-namespace -n dask-operator \
#       --generate-name dask-kubernetes-operator
# ).  The operator creates the scheduler Deployment, its ClusterIP Service
# `fmapflow-scheduler` (comm 8786, dashboard 8787) and the worker pods; the driver Job
# (driver-job.yaml) runs `fmapflow run --scheduler tcp://fmapflow-scheduler:8786`.
#   kubectl scale daskworkergroup fmapflow-default --replicas=16
#   kubectl port-forward svc/fmapflow-scheduler 8787:8787    # http://127.0.0.1:8787
# Same pod specs as in daskjob.yaml (tests/test_clusters.py checks it), built like
# dask_kubernetes.operator.make_cluster_spec but with the `dask scheduler` / `dask worker`
# commands (distributed 2026.6+ has no dask-scheduler / dask-worker executables).
apiVersion: kubernetes.dask.org/v1
kind: DaskCluster
metadata:
  name: fmapflow
  labels: {app.kubernetes.io/part-of: fmapflow}
spec:
  idleTimeout: 0
  worker:
    replicas: 4
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: worker
          image: fmapflow:latest
          # one single-threaded worker per pod (the operator sets DASK_WORKER_NAME and
          # DASK_SCHEDULER_ADDRESS, which `dask worker` reads); scale with the replicas
          args: [dask, worker, --name, "$(DASK_WORKER_NAME)", --dashboard,
                 --dashboard-address, "8788", --nthreads, "1", --memory-limit, 2GiB,
                 --local-directory, /tmp/dask]
          env:
            - {name: OMP_NUM_THREADS, value: "1"}
            - {name: OPENBLAS_NUM_THREADS, value: "1"}
            - {name: MKL_NUM_THREADS, value: "1"}
          resources:
            requests: {cpu: "1", memory: 2304Mi}
            limits: {memory: 2560Mi}
          ports:
            - {name: http-dashboard, containerPort: 8788, protocol: TCP}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          volumeMounts:
            - {name: data, mountPath: /data}
            - {name: scratch, mountPath: /tmp}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: fmapflow-data}
        - name: scratch
          emptyDir: {}
  scheduler:
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001}
      containers:
        - name: scheduler
          image: fmapflow:latest
          # 0.0.0.0 inside the pod only: the ClusterIP Service below decides who reaches it
          args: [dask, scheduler, --host, 0.0.0.0]
          env:
            - {name: OMP_NUM_THREADS, value: "1"}
            - {name: OPENBLAS_NUM_THREADS, value: "1"}
            - {name: MKL_NUM_THREADS, value: "1"}
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 4Gi}
          ports:
            - {name: tcp-comm, containerPort: 8786, protocol: TCP}
            - {name: http-dashboard, containerPort: 8787, protocol: TCP}
          readinessProbe:
            httpGet: {port: http-dashboard, path: /health}
            initialDelaySeconds: 0
            periodSeconds: 1
            timeoutSeconds: 300
          livenessProbe:
            httpGet: {port: http-dashboard, path: /health}
            initialDelaySeconds: 15
            periodSeconds: 20
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
    service:
      type: ClusterIP
      selector:
        dask.org/cluster-name: fmapflow
        dask.org/component: scheduler
      ports:
        - {name: tcp-comm, protocol: TCP, port: 8786, targetPort: tcp-comm}
        - {name: http-dashboard, protocol: TCP, port: 8787, targetPort: http-dashboard}
