# kubectl apply -k deploy/kubernetes   (set your registry's image below)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources: [pvc.yaml, scheduler.yaml, worker.yaml, driver-job.yaml]
images:
  - name: fmapflow
    newName: fmapflow
    newTag: latest
