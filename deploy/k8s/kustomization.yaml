# kubectl apply -k deploy/k8s   (ServiceMonitor and PrometheusRule need prometheus-operator,
# whose Prometheus must select them: add its selector labels, e.g. `release: <name>`; the HPA's
# CPU metric needs metrics-server). Not listed: prometheus-adapter-rules.yaml, whose rule goes
# into prometheus-adapter's own config (docs/operations.md, "Autoscaling").
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - pdb.yaml
  - hpa.yaml
  - servicemonitor.yaml
  - prometheusrule.yaml
