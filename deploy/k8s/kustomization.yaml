resources: [configmap.yaml, deployment.yaml, service.yaml, hpa.yaml, pdb.yaml]
