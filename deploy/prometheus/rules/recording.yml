# Recording rules of ssp-serve (docs/operations.md). Aggregated per namespace and job (all pods
# and workers of one deployment), over 5-minute rates.
groups:
  - name: ssp-serve.recording
    rules:
      # --- end-to-end latency of POST /predict, per agent band -----------------------------
      - record: agents:ssp_request_duration_seconds:p50_5m
        expr: histogram_quantile(0.50, sum by (namespace, job, agents, le) (rate(ssp_request_duration_seconds_bucket[5m])))
      - record: agents:ssp_request_duration_seconds:p95_5m
        expr: histogram_quantile(0.95, sum by (namespace, job, agents, le) (rate(ssp_request_duration_seconds_bucket[5m])))
      - record: agents:ssp_request_duration_seconds:p99_5m
        expr: histogram_quantile(0.99, sum by (namespace, job, agents, le) (rate(ssp_request_duration_seconds_bucket[5m])))
      - record: agents:ssp_request_duration_seconds:rate5m
        expr: sum by (namespace, job, agents) (rate(ssp_request_duration_seconds_count[5m]))
      # --- per stage (queue, rasterise, forward, decode) and agent band ---------------------
      - record: stage_agents:ssp_stage_duration_seconds:p50_5m
        expr: histogram_quantile(0.50, sum by (namespace, job, stage, agents, le) (rate(ssp_stage_duration_seconds_bucket[5m])))
      - record: stage_agents:ssp_stage_duration_seconds:p95_5m
        expr: histogram_quantile(0.95, sum by (namespace, job, stage, agents, le) (rate(ssp_stage_duration_seconds_bucket[5m])))
      - record: stage_agents:ssp_stage_duration_seconds:p99_5m
        expr: histogram_quantile(0.99, sum by (namespace, job, stage, agents, le) (rate(ssp_stage_duration_seconds_bucket[5m])))
      # --- errors and throughput (probes and scrapes left out) ------------------------------
      - record: job:ssp_requests:rate5m
        expr: sum by (namespace, job) (rate(ssp_requests_total{endpoint!~"/metrics|/healthz|/readyz"}[5m]))
      # "or ... * 0": 0, not no series, while no 5xx has ever been answered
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
      # --- queue fill per pod (instance) and model: 1 = the next request gets 503 -----------
      - record: instance_model:ssp_queue_fill:ratio
        expr: sum by (namespace, job, instance, model) (ssp_queue_depth) / sum by (namespace, job, instance, model) (ssp_queue_capacity)
