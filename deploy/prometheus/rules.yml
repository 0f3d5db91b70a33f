# Recording and alerting rules for CRT-6D Serve (checked by `promtool check config` via rule_files).
groups:
  - name: crt6d.recording
    rules:
      - record: crt6d:request_duration_seconds:p99_5m
        expr: histogram_quantile(0.99, sum by (le, transport) (rate(crt6d_request_duration_seconds_bucket[5m])))
      - record: crt6d:requests:rate5m
        expr: sum by (transport, code) (rate(crt6d_requests_total[5m]))
      - record: crt6d:batch_size:mean5m
        expr: sum(rate(crt6d_batch_size_sum[5m])) / clamp_min(sum(rate(crt6d_batch_size_count[5m])), 1e-9)

  - name: crt6d.alerts
    rules:
      - alert: Crt6dDown
        expr: up{job="crt6d"} == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "CRT-6D service {{ $labels.instance }} is not scrapeable"
      - alert: Crt6dHighLatency
        expr: histogram_quantile(0.99, sum by (le) (rate(crt6d_request_duration_seconds_bucket{code="OK"}[5m]))) > 0.5
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "CRT-6D p99 latency above 500 ms for 10 minutes"
      - alert: Crt6dRejecting
        expr: sum(rate(crt6d_rejected_requests_total[5m])) / clamp_min(sum(rate(crt6d_requests_total[5m])), 1e-9) > 0.05
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "CRT-6D rejects more than 5% of requests (queue full, deadlines, draining)"
      - alert: Crt6dQueueSaturated
        expr: max(crt6d_queue_depth) > 200
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "CRT-6D batcher queue above 200 crops for 5 minutes (default --max-queue is 256)"
