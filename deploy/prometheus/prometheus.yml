# Prometheus for a local ssp-serve (`make monitor`; docs/operations.md). Scrapes the service on
# 127.0.0.1:8000 (`make serve`); tools/prom_local.py renders a copy for another address. Rule
# files are resolved relative to this file.
global:
  scrape_interval: 5s
  evaluation_interval: 5s
  external_labels:
    monitor: ssp-local

rule_files:
  - rules/recording.yml
  - rules/alerts.yml

scrape_configs:
  - job_name: ssp-serve
    metrics_path: /metrics
    scrape_timeout: 4s
    static_configs:
      - targets: ["127.0.0.1:8000"]
