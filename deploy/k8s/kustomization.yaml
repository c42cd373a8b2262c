# kubectl apply -k deploy/k8s   (ServiceMonitor and PrometheusRule need prometheus-operator;
# the adapter ConfigMap is for prometheus-adapter's namespace: see docs/operations.md)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - pdb.yaml
  - hpa.yaml
  - servicemonitor.yaml
  - prometheusrule.yaml
  - prometheus-adapter-rules.yaml
