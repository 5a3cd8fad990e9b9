# The Dask scheduler: one pod, reachable only inside the cluster (ClusterIP Service) and,
# through the NetworkPolicy, only from fmapflow pods.  Dashboard: 
#   kubectl port-forward svc/fmapflow-scheduler 8787:8787   ->  http://127.0.0.1:8787
apiVersion: apps/v1
kind: Deployment
metadata:
  name: fmapflow-scheduler
  labels: {app.kubernetes.io/name: fmapflow-scheduler, app.kubernetes.io/part-of: fmapflow}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: fmapflow-scheduler}
  template:
    metadata:
      labels: {app.kubernetes.io/name: fmapflow-scheduler, app.kubernetes.io/part-of: fmapflow}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001}
      containers:
        - name: scheduler
          image: fmapflow:latest
          # 0.0.0.0 inside the pod only: exposure is decided by the Service below.
          command: [dask, scheduler, --host, 0.0.0.0, --port, "8786",
                    --dashboard-address, ":8787"]
          ports:
            - {name: comm, containerPort: 8786}
            - {name: dashboard, containerPort: 8787}
          readinessProbe:
            tcpSocket: {port: comm}
            periodSeconds: 5
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 4Gi}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
---
apiVersion: v1
kind: Service
metadata:
  name: fmapflow-scheduler
  labels: {app.kubernetes.io/part-of: fmapflow}
spec:
  type: ClusterIP
  selector: {app.kubernetes.io/name: fmapflow-scheduler}
  ports:
    - {name: comm, port: 8786, targetPort: comm}
    - {name: dashboard, port: 8787, targetPort: dashboard}
---
# Only pods of this deployment (workers, driver) may talk to the scheduler; enforced when
# the cluster's network plugin supports NetworkPolicy.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: fmapflow-scheduler
  labels: {app.kubernetes.io/part-of: fmapflow}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: fmapflow-scheduler}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {app.kubernetes.io/part-of: fmapflow}
