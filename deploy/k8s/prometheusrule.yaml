# deploy/prometheus/rules/{recording,alerts}.yml for prometheus-operator, written
# by `python tools/prom_local.py --write-prometheusrule` (checked by the tests).
apiVersion: monitoring.coreos.com/v1
kind: PrometheusRule
metadata:
  name: ssp-serve
  labels:
    app.kubernetes.io/name: ssp-serve
spec:
  groups:
  - name: ssp-serve.recording
    rules:
    - record: agents:ssp_request_duration_seconds:p50_5m
      expr: histogram_quantile(0.50, sum by (namespace, job, agents, le) (rate(ssp_request_duration_seconds_bucket[5m])))
    - record: agents:ssp_request_duration_seconds:p95_5m
      expr: histogram_quantile(0.95, sum by (namespace, job, agents, le) (rate(ssp_request_duration_seconds_bucket[5m])))
    - record: agents:ssp_request_duration_seconds:p99_5m
      expr: histogram_quantile(0.99, sum by (namespace, job, agents, le) (rate(ssp_request_duration_seconds_bucket[5m])))
    - record: agents:ssp_request_duration_seconds:rate5m
      expr: sum by (namespace, job, agents) (rate(ssp_request_duration_seconds_count[5m]))
    - record: stage_agents:ssp_stage_duration_seconds:p50_5m
      expr: histogram_quantile(0.50, sum by (namespace, job, stage, agents, le) (rate(ssp_stage_duration_seconds_bucket[5m])))
    - record: stage_agents:ssp_stage_duration_seconds:p95_5m
      expr: histogram_quantile(0.95, sum by (namespace, job, stage, agents, le) (rate(ssp_stage_duration_seconds_bucket[5m])))
    - record: stage_agents:ssp_stage_duration_seconds:p99_5m
      expr: histogram_quantile(0.99, sum by (namespace, job, stage, agents, le) (rate(ssp_stage_duration_seconds_bucket[5m])))
    - record: job:ssp_requests:rate5m
      expr: sum by (namespace, job) (rate(ssp_requests_total{endpoint!~"/metrics|/healthz|/readyz"}[5m]))
    - record: job:ssp_requests_errors:ratio_rate5m
      expr: |
        (
          sum by (namespace, job) (rate(ssp_requests_total{endpoint!~"/metrics|/healthz|/readyz", code=~"5.."}[5m]))
          or
          sum by (namespace, job) (rate(ssp_requests_total{endpoint!~"/metrics|/healthz|/readyz"}[5m])) * 0
        )
        /
        sum by (namespace, job) (rate(ssp_requests_total{endpoint!~"/metrics|/healthz|/readyz"}[5m]))
    - record: job:ssp_scenes:rate5m
      expr: sum by (namespace, job) (rate(ssp_scene_agents_count[5m]))
    - record: job:ssp_agents:rate5m
      expr: sum by (namespace, job) (rate(ssp_predictions_total[5m]))
    - record: job:ssp_fallbacks:ratio_rate5m
      expr: |
        sum by (namespace, job) (rate(ssp_predictions_total{source="fallback"}[5m]))
        /
        sum by (namespace, job) (rate(ssp_predictions_total[5m]))
    - record: instance_model:ssp_queue_fill:ratio
      expr: sum by (namespace, job, instance, model) (ssp_queue_depth) / sum by (namespace, job, instance, model) (ssp_queue_capacity)
  - name: ssp-serve.alerts
    rules:
    - alert: SspLatencyObjectiveMissed
      expr: |
        agents:ssp_request_duration_seconds:p95_5m > 0.5
        and on (namespace, job, agents)
        agents:ssp_request_duration_seconds:rate5m > 0.05
      for: 10m
      labels:
        severity: page
      annotations:
        summary: ssp-serve p95 latency above 500 ms for {{ $labels.agents }} agents
        description: p95 of POST /predict is {{ $value | humanize }}s (objective 0.5 s) for requests of {{ $labels.agents }} agents in {{ $labels.job }}.
    - alert: SspErrorRatioHigh
      expr: job:ssp_requests_errors:ratio_rate5m > 0.01
      for: 5m
      labels:
        severity: page
      annotations:
        summary: ssp-serve answers more than 1 % of requests with 5xx
        description: '{{ $value | humanizePercentage }} of API requests in {{ $labels.job }} answered 5xx over 5 min.'
    - alert: SspQueueSaturated
      expr: instance_model:ssp_queue_fill:ratio > 0.75
      for: 2m
      labels:
        severity: warn
      annotations:
        summary: ssp-serve queue of {{ $labels.model }} on {{ $labels.instance }} over 75 % full
        description: The batch queue is {{ $value | humanizePercentage }} full; at 100 % requests get 503 with Retry-After. Add replicas (the HPA should) or check the forward latency.
    - alert: SspShedding
      expr: sum by (namespace, job, instance) (rate(ssp_requests_total{code="503", endpoint!~"/metrics|/healthz|/readyz"}[5m])) > 0
      for: 5m
      labels:
        severity: warn
      annotations:
        summary: ssp-serve on {{ $labels.instance }} refuses requests with 503
        description: '{{ $value | humanize }} requests/s refused (queue full or model not ready) on {{ $labels.instance }}.'
    - alert: SspNotReady
      expr: min by (namespace, job, instance) (ssp_ready) == 0
      for: 5m
      labels:
        severity: page
      annotations:
        summary: ssp-serve on {{ $labels.instance }} not ready for 5 minutes
        description: 'ssp_ready is 0: a model is not loaded or warmed up (see /readyz and the log).'
    - alert: SspDown
      expr: up{job="ssp-serve"} == 0
      for: 2m
      labels:
        severity: page
      annotations:
        summary: ssp-serve target {{ $labels.instance }} not scraped for 2 minutes
        description: Prometheus cannot scrape /metrics of {{ $labels.instance }}.
