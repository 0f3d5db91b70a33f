# Prometheus for CRT-6D Serve (docker compose: the service is reachable as service:8080).
# Metric names: service/metrics.py (crt6d_ prefix); tests/test_deploy.py checks this file with
# `promtool check config` and that the rules only use exported metrics.
global:
  scrape_interval: 5s
  evaluation_interval: 15s
  external_labels:
    deployment: crt6d-compose

rule_files:
  - rules.yml

scrape_configs:
  - job_name: crt6d
    metrics_path: /metrics
    # the compose service serves TLS (its certificate is in ./secrets); /metrics itself needs no token
    scheme: https
    tls_config:
      insecure_skip_verify: true
    static_configs:
      - targets: ["service:8080"]
        labels:
          service: crt6d

  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
