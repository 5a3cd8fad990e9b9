# One run as a DaskJob of the Dask Operator: the operator starts a Dask cluster named
# fmapflow-job (same scheduler and worker pods as daskcluster.yaml) and the job pod
# fmapflow-job-runner, and deletes the cluster when that pod succeeds.
#   kubectl apply -f pvc.yaml && kubectl apply -f daskjob.yaml
#   kubectl logs -f pod/fmapflow-job-runner
#   kubectl port-forward svc/fmapflow-job-scheduler 8787:8787    # http://127.0.0.1:8787
# The job pod gets DASK_SCHEDULER_ADDRESS from the operator
# (tcp://fmapflow-job-scheduler.<namespace>.svc.cluster.local:8786); `fmapflow run` without
# --workers / --scheduler / --scheduler-file / --cluster connects to it.  A failed driver is
# restarted in its pod (restartPolicy OnFailure) and resumes from the store; to run again
# after a change: kubectl delete -f daskjob.yaml && kubectl apply -f daskjob.yaml
apiVersion: kubernetes.dask.org/v1
kind: DaskJob
metadata:
  name: fmapflow-job
  labels: {app.kubernetes.io/part-of: fmapflow}
spec:
  job:
    spec:
      restartPolicy: OnFailure
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: job
          image: fmapflow:latest
          args: [fmapflow, run, --input, /data/shapes, --store, /data/run.zarr]
          env:
            - {name: OMP_NUM_THREADS, value: "1"}
            - {name: OPENBLAS_NUM_THREADS, value: "1"}
            - {name: MKL_NUM_THREADS, value: "1"}
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {memory: 4Gi}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: fmapflow-data}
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
            dask.org/cluster-name: fmapflow-job
            dask.org/component: scheduler
          ports:
            - {name: tcp-comm, protocol: TCP, port: 8786, targetPort: tcp-comm}
            - {name: http-dashboard, protocol: TCP, port: 8787, targetPort: http-dashboard}
