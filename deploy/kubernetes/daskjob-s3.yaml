# One run as a DaskJob with the meshes and the store on object storage (S3, or MinIO / Ceph
# RGW / any S3 API): no shared volume.  The driver and the workers (which write the store)
# reach the bucket through the same Secret's AWS_* variables, which s3fs reads (the store's
# lock and resume work there as on a file system: fmapflow.locations, fmapflow.workflow.lock).
#   kubectl create secret generic fmapflow-s3 --from-literal=AWS_ACCESS_KEY_ID=... \
#       --from-literal=AWS_SECRET_ACCESS_KEY=... [--from-literal=AWS_ENDPOINT_URL=http://minio:9000]
#   kubectl apply -f daskjob-s3.yaml && kubectl logs -f pod/fmapflow-s3-job-runner
# Edit the bucket below.  A restarted driver pod resumes from the store; the lock of the
# driver it replaces is taken over once its heartbeat is 10 minutes old (or remove
# s3://.../run.zarr/.fmapflow.lock).  The image needs `pip install fmapflow[s3]`
# (deploy/docker/Dockerfile installs it).
apiVersion: kubernetes.dask.org/v1
kind: DaskJob
metadata:
  name: fmapflow-s3-job
  labels: {app.kubernetes.io/part-of: fmapflow}
spec:
  job:
    spec:
      restartPolicy: OnFailure
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: job
          image: fmapflow:latest
          args: [fmapflow, run, --input, "s3://my-bucket/shapes/", --store,
                 "s3://my-bucket/runs/run.zarr"]
          envFrom:
            - secretRef: {name: fmapflow-s3}
          env:
            - {name: OMP_NUM_THREADS, value: "1"}
            - {name: OPENBLAS_NUM_THREADS, value: "1"}
            - {name: MKL_NUM_THREADS, value: "1"}
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {memory: 4Gi}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
  cluster:
    spec:
      idleTimeout: 0
      worker:
        replicas: 4
        spec:
          securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001,
                            fsGroup: 10001}
          containers:
            - name: worker
              image: fmapflow:latest
              args: [dask, worker, --name, "$(DASK_WORKER_NAME)", --dashboard,
                     --dashboard-address, "8788", --nthreads, "1", --memory-limit, 2GiB,
                     --local-directory, /tmp/dask]
              env:
                - {name: OMP_NUM_THREADS, value: "1"}
                - {name: OPENBLAS_NUM_THREADS, value: "1"}
                - {name: MKL_NUM_THREADS, value: "1"}
              envFrom:
                - secretRef: {name: fmapflow-s3}
              resources:
                requests: {cpu: "1", memory: 2304Mi}
                limits: {memory: 2560Mi}
              ports:
                - {name: http-dashboard, containerPort: 8788, protocol: TCP}
              securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
              volumeMounts:
                - {name: scratch, mountPath: /tmp}
          volumes:
            - name: scratch
              emptyDir: {}
      scheduler:
        spec:
          securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001}
          containers:
            - name: scheduler
              image: fmapflow:latest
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
            dask.org/cluster-name: fmapflow-s3-job
            dask.org/component: scheduler
          ports:
            - {name: tcp-comm, protocol: TCP, port: 8786, targetPort: tcp-comm}
            - {name: http-dashboard, protocol: TCP, port: 8787, targetPort: http-dashboard}
