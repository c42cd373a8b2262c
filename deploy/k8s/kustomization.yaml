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
  - networkpolicy.yaml
# The API keys (app/auth.py's format; no key in the file, only its sha256). With an empty file
# every route but the probes answers 401. A stable name (no hash suffix), so that an in-place
# update reaches the running pods without a restart (docs/operations.md, "API keys").
secretGenerator:
  - name: ssp-serve-api-keys
    files:
      - api-keys.txt
generatorOptions:
  disableNameSuffixHash: true
# The namespaces whose pods may call the service (the NetworkPolicy's only sources); the
# monitoring namespace is the one whose Prometheus scrapes /metrics.
patches:
  - target:
      kind: NetworkPolicy
      name: ssp-serve
    patch: |-
      - op: replace
        path: /spec/ingress/0/from/0/namespaceSelector/matchExpressions/0/values
        value: [ssp-clients, monitoring]
