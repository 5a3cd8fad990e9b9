# kubectl apply -k deploy/kubernetes   (needs the Dask Operator; set your registry's image
# below, it is applied to the DaskCluster's pods too).  daskjob.yaml is the one-shot
# alternative to daskcluster.yaml + driver-job.yaml (kubectl apply -f daskjob.yaml);
# legacy/ runs without the operator.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources: [pvc.yaml, daskcluster.yaml, networkpolicy.yaml, driver-job.yaml]
images:
  - name: fmapflow
    newName: fmapflow
    newTag: latest
