# promtool test rules deploy/prometheus/tests/rules_test.yml (run by tests/test_deploy.py).
# One pod "a" serving two agent bands: "2-8" well inside the objective, "513+" at 0.5-1 s; 1 of
# 61 API requests answered 503 (the 600 /healthz probes per minute must not dilute that); the
# queue 50 of 64 full; a second pod "b" not ready and not scraped.
rule_files:
  - ../rules/recording.yml
  - ../rules/alerts.yml

evaluation_interval: 1m

tests:
  - interval: 1m
    input_series:
      # 60 requests/min of 2-8 agents: 30 <= 50 ms, 54 <= 100 ms, all <= 500 ms
      - series: 'ssp_request_duration_seconds_bucket{job="ssp-serve",instance="a",agents="2-8",le="0.05"}'
        values: '0+30x30'
      - series: 'ssp_request_duration_seconds_bucket{job="ssp-serve",instance="a",agents="2-8",le="0.1"}'
        values: '0+54x30'
      - series: 'ssp_request_duration_seconds_bucket{job="ssp-serve",instance="a",agents="2-8",le="0.5"}'
        values: '0+60x30'
      - series: 'ssp_request_duration_seconds_bucket{job="ssp-serve",instance="a",agents="2-8",le="1.0"}'
        values: '0+60x30'
      - series: 'ssp_request_duration_seconds_bucket{job="ssp-serve",instance="a",agents="2-8",le="+Inf"}'
        values: '0+60x30'
      - series: 'ssp_request_duration_seconds_count{job="ssp-serve",instance="a",agents="2-8"}'
        values: '0+60x30'
      # 12 requests/min of 513+ agents, all between 0.5 and 1 s
      - series: 'ssp_request_duration_seconds_bucket{job="ssp-serve",instance="a",agents="513+",le="0.05"}'
        values: '0x30'
      - series: 'ssp_request_duration_seconds_bucket{job="ssp-serve",instance="a",agents="513+",le="0.1"}'
        values: '0x30'
      - series: 'ssp_request_duration_seconds_bucket{job="ssp-serve",instance="a",agents="513+",le="0.5"}'
        values: '0x30'
      - series: 'ssp_request_duration_seconds_bucket{job="ssp-serve",instance="a",agents="513+",le="1.0"}'
        values: '0+12x30'
      - series: 'ssp_request_duration_seconds_bucket{job="ssp-serve",instance="a",agents="513+",le="+Inf"}'
        values: '0+12x30'
      - series: 'ssp_request_duration_seconds_count{job="ssp-serve",instance="a",agents="513+"}'
        values: '0+12x30'
      # forward stage of the 2-8 band: half <= 50 ms, all <= 100 ms
      - series: 'ssp_stage_duration_seconds_bucket{job="ssp-serve",instance="a",stage="forward",agents="2-8",le="0.05"}'
        values: '0+30x30'
      - series: 'ssp_stage_duration_seconds_bucket{job="ssp-serve",instance="a",stage="forward",agents="2-8",le="0.1"}'
        values: '0+60x30'
      - series: 'ssp_stage_duration_seconds_bucket{job="ssp-serve",instance="a",stage="forward",agents="2-8",le="+Inf"}'
        values: '0+60x30'
      - series: 'ssp_requests_total{job="ssp-serve",instance="a",endpoint="/predict",code="200"}'
        values: '0+60x30'
      - series: 'ssp_requests_total{job="ssp-serve",instance="a",endpoint="/predict",code="503"}'
        values: '0+1x30'
      - series: 'ssp_requests_total{job="ssp-serve",instance="a",endpoint="/healthz",code="200"}'
        values: '0+600x30'
      - series: 'ssp_scene_agents_count{job="ssp-serve",instance="a"}'
        values: '0+60x30'
      - series: 'ssp_predictions_total{job="ssp-serve",instance="a",source="model"}'
        values: '0+240x30'
      - series: 'ssp_predictions_total{job="ssp-serve",instance="a",source="fallback"}'
        values: '0+60x30'
      - series: 'ssp_queue_depth{job="ssp-serve",instance="a",model="ssp-all"}'
        values: '50x30'
      - series: 'ssp_queue_capacity{job="ssp-serve",instance="a",model="ssp-all"}'
        values: '64x30'
      - series: 'ssp_ready{job="ssp-serve",instance="a"}'
        values: '1x30'
      - series: 'ssp_ready{job="ssp-serve",instance="b"}'
        values: '0x30'
      - series: 'up{job="ssp-serve",instance="a"}'
        values: '1x30'
      - series: 'up{job="ssp-serve",instance="b"}'
        values: '0x30'

    promql_expr_test:
      - expr: agents:ssp_request_duration_seconds:p50_5m
        eval_time: 10m
        exp_samples:
          - labels: 'agents:ssp_request_duration_seconds:p50_5m{job="ssp-serve",agents="2-8"}'
            value: 0.05
          - labels: 'agents:ssp_request_duration_seconds:p50_5m{job="ssp-serve",agents="513+"}'
            value: 0.75
      - expr: agents:ssp_request_duration_seconds:p95_5m
        eval_time: 10m
        exp_samples:
          - labels: 'agents:ssp_request_duration_seconds:p95_5m{job="ssp-serve",agents="2-8"}'
            value: 0.2999999999999998  # 0.1 + 0.4 * (0.95 - 0.9) / 0.1, as float64 gives it
          - labels: 'agents:ssp_request_duration_seconds:p95_5m{job="ssp-serve",agents="513+"}'
            value: 0.975
      - expr: agents:ssp_request_duration_seconds:p99_5m
        eval_time: 10m
        exp_samples:
          - labels: 'agents:ssp_request_duration_seconds:p99_5m{job="ssp-serve",agents="2-8"}'
            value: 0.45999999999999996  # 0.1 + 0.4 * 0.09 / 0.1
          - labels: 'agents:ssp_request_duration_seconds:p99_5m{job="ssp-serve",agents="513+"}'
            value: 0.995
      - expr: stage_agents:ssp_stage_duration_seconds:p95_5m
        eval_time: 10m
        exp_samples:
          - labels: 'stage_agents:ssp_stage_duration_seconds:p95_5m{job="ssp-serve",stage="forward",agents="2-8"}'
            value: 0.095
      - expr: job:ssp_requests:rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'job:ssp_requests:rate5m{job="ssp-serve"}'
            value: 1.0166666666666666
      - expr: job:ssp_requests_errors:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'job:ssp_requests_errors:ratio_rate5m{job="ssp-serve"}'
            value: 0.01639344262295082
      - expr: job:ssp_scenes:rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'job:ssp_scenes:rate5m{job="ssp-serve"}'
            value: 1
      - expr: job:ssp_agents:rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'job:ssp_agents:rate5m{job="ssp-serve"}'
            value: 5
      - expr: job:ssp_fallbacks:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'job:ssp_fallbacks:ratio_rate5m{job="ssp-serve"}'
            value: 0.2
      - expr: instance_model:ssp_queue_fill:ratio
        eval_time: 10m
        exp_samples:
          - labels: 'instance_model:ssp_queue_fill:ratio{job="ssp-serve",instance="a",model="ssp-all"}'
            value: 0.78125

    alert_rule_test:
      # pending, not yet firing: the latency objective needs 10 minutes
      - alertname: SspLatencyObjectiveMissed
        eval_time: 6m
        exp_alerts: []
      - alertname: SspLatencyObjectiveMissed
        eval_time: 16m
        exp_alerts:
          - exp_labels:
              severity: page
              job: ssp-serve
              agents: "513+"
            exp_annotations:
              summary: "ssp-serve p95 latency above 500 ms for 513+ agents"
              description: "p95 of POST /predict is 975ms (objective 0.5 s) for requests of 513+ agents in ssp-serve."
      - alertname: SspErrorRatioHigh
        eval_time: 3m
        exp_alerts: []
      - alertname: SspErrorRatioHigh
        eval_time: 10m
        exp_alerts:
          - exp_labels:
              severity: page
              job: ssp-serve
            exp_annotations:
              summary: "ssp-serve answers more than 1 % of requests with 5xx"
              description: "1.639% of API requests in ssp-serve answered 5xx over 5 min."
      - alertname: SspQueueSaturated
        eval_time: 1m
        exp_alerts: []
      - alertname: SspQueueSaturated
        eval_time: 5m
        exp_alerts:
          - exp_labels:
              severity: warn
              job: ssp-serve
              instance: a
              model: ssp-all
            exp_annotations:
              summary: "ssp-serve queue of ssp-all on a over 75 % full"
              description: "The batch queue is 78.12% full; at 100 % requests get 503 with Retry-After. Add replicas (the HPA should) or check the forward latency."
      - alertname: SspShedding
        eval_time: 10m
        exp_alerts:
          - exp_labels:
              severity: warn
              job: ssp-serve
              instance: a
            exp_annotations:
              summary: "ssp-serve on a refuses requests with 503"
              description: "16.67m requests/s refused (queue full or model not ready) on a."
      - alertname: SspNotReady
        eval_time: 10m
        exp_alerts:
          - exp_labels:
              severity: page
              job: ssp-serve
              instance: b
            exp_annotations:
              summary: "ssp-serve on b not ready for 5 minutes"
              description: "ssp_ready is 0: a model is not loaded or warmed up (see /readyz and the log)."
      - alertname: SspDown
        eval_time: 10m
        exp_alerts:
          - exp_labels:
              severity: page
              job: ssp-serve
              instance: b
            exp_annotations:
              summary: "ssp-serve target b not scraped for 2 minutes"
              description: "Prometheus cannot scrape /metrics of b."

  # A healthy pod that never answered 5xx: the error ratio is 0 (a series, not none), no alert.
  - interval: 1m
    input_series:
      - series: 'ssp_requests_total{job="ssp-serve",instance="c",endpoint="/predict",code="200"}'
        values: '0+60x20'
      - series: 'ssp_requests_total{job="ssp-serve",instance="c",endpoint="/predict",code="422"}'
        values: '0+6x20'
      - series: 'ssp_ready{job="ssp-serve",instance="c"}'
        values: '1x20'
      - series: 'up{job="ssp-serve",instance="c"}'
        values: '1x20'
    promql_expr_test:
      - expr: job:ssp_requests_errors:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'job:ssp_requests_errors:ratio_rate5m{job="ssp-serve"}'
            value: 0
    alert_rule_test:
      - alertname: SspErrorRatioHigh
        eval_time: 15m
        exp_alerts: []
      - alertname: SspNotReady
        eval_time: 15m
        exp_alerts: []
      - alertname: SspDown
        eval_time: 15m
        exp_alerts: []
