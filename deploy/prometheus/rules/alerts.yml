# Alert rules of ssp-serve (docs/operations.md, "Alerts"). Thresholds: the latency objective is
# p95 <= 500 ms per agent band with traffic; errors are 5xx answers of the API.
groups:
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
          summary: "ssp-serve p95 latency above 500 ms for {{ $labels.agents }} agents"
          description: "p95 of POST /predict is {{ $value | humanize }}s (objective 0.5 s) for requests of {{ $labels.agents }} agents in {{ $labels.job }}."
      - alert: SspErrorRatioHigh
        expr: job:ssp_requests_errors:ratio_rate5m > 0.01
        for: 5m
        labels:
          severity: page
        annotations:
          summary: "ssp-serve answers more than 1 % of requests with 5xx"
          description: "{{ $value | humanizePercentage }} of API requests in {{ $labels.job }} answered 5xx over 5 min."
      - alert: SspQueueSaturated
        expr: instance_model:ssp_queue_fill:ratio > 0.75
        for: 2m
        labels:
          severity: warn
        annotations:
          summary: "ssp-serve queue of {{ $labels.model }} on {{ $labels.instance }} over 75 % full"
          description: "The batch queue is {{ $value | humanizePercentage }} full; at 100 % requests get 503 with Retry-After. Add replicas (the HPA should) or check the forward latency."
      - alert: SspShedding
        expr: sum by (namespace, job, instance) (rate(ssp_requests_total{code="503", endpoint!~"/metrics|/healthz|/readyz"}[5m])) > 0
        for: 5m
        labels:
          severity: warn
        annotations:
          summary: "ssp-serve on {{ $labels.instance }} refuses requests with 503"
          description: "{{ $value | humanize }} requests/s refused (queue full or model not ready) on {{ $labels.instance }}."
      - alert: SspNotReady
        expr: min by (namespace, job, instance) (ssp_ready) == 0
        for: 5m
        labels:
          severity: page
        annotations:
          summary: "ssp-serve on {{ $labels.instance }} not ready for 5 minutes"
          description: "ssp_ready is 0: a model is not loaded or warmed up (see /readyz and the log)."
      - alert: SspDown
        expr: up{job="ssp-serve"} == 0
        for: 2m
        labels:
          severity: page
        annotations:
          summary: "ssp-serve target {{ $labels.instance }} not scraped for 2 minutes"
          description: "Prometheus cannot scrape /metrics of {{ $labels.instance }}."
