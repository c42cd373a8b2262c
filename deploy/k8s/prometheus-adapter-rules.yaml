# The prometheus-adapter rule that serves ssp_queue_depth_avg1m (custom.metrics.k8s.io, per
# pod) to the HPA. Merge its `rules` into the adapter's config (or the Helm chart's
# `rules.custom` value); it needs the namespace and pod labels that the ServiceMonitor's
# scrape attaches.
apiVersion: v1
kind: ConfigMap
metadata:
  name: prometheus-adapter-ssp-serve
  labels:
    app.kubernetes.io/name: ssp-serve
    app.kubernetes.io/component: metrics
data:
  config.yaml: |
    rules:
      - seriesQuery: 'ssp_queue_depth{namespace!="",pod!=""}'
        resources:
          overrides:
            namespace:
              resource: namespace
            pod:
              resource: pod
        name:
          matches: "^ssp_queue_depth$"
          as: "ssp_queue_depth_avg1m"
        metricsQuery: 'sum by (<<.GroupBy>>) (avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m]))'
