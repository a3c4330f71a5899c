# Unit tests of alerts.yml: `promtool test rules deploy/prometheus/alerts_test.yml` (run by ctest).
rule_files:
  - alerts.yml
evaluation_interval: 30s
tests:
  # Slow replica: 2 Act/s, half of them over 500 ms -> the latency objective pages; the fast one is quiet.
  - interval: 30s
    input_series:
      - series: 'stwam_request_duration_seconds_bucket{job="stwam-server",instance="slow:9090",rpc="Act",code="OK",le="0.5"}'
        values: '0+30x60'
      - series: 'stwam_request_duration_seconds_bucket{job="stwam-server",instance="slow:9090",rpc="Act",code="OK",le="+Inf"}'
        values: '0+60x60'
      - series: 'stwam_request_duration_seconds_count{job="stwam-server",instance="slow:9090",rpc="Act",code="OK"}'
        values: '0+60x60'
      - series: 'stwam_requests_total{job="stwam-server",instance="slow:9090",rpc="Act",code="OK"}'
        values: '0+60x60'
      - series: 'stwam_requests_total{job="stwam-server",instance="slow:9090",rpc="Act",code="INTERNAL"}'
        values: '0+6x60'
      - series: 'stwam_queue_depth{job="stwam-server",instance="slow:9090"}'
        values: '40x60'
      - series: 'stwam_model_ready{job="stwam-server",instance="slow:9090"}'
        values: '1x60'
      - series: 'stwam_model_ready{job="stwam-server",instance="loading:9090"}'
        values: '0x60'
      - series: 'up{job="stwam-server",instance="slow:9090"}'
        values: '1x60'
    alert_rule_test:
      - eval_time: 20m
        alertname: StwamActLatencyObjective
        exp_alerts:
          - exp_labels: {severity: page, job: stwam-server}
            exp_annotations:
              summary: "Fewer than 99% of action queries finish within 500 ms (stwam-server)"
              description: >-
                50% within 500 ms over 5 minutes. Check the per-stage latency panel
                (stwam_inference_duration_seconds), the queue wait and the batch size; add replicas if the queue is
                the cause.
      - eval_time: 20m
        alertname: StwamErrorRateHigh
        exp_alerts:
          - exp_labels: {severity: page, job: stwam-server}
            exp_annotations:
              summary: "9.091% of RPCs fail with server-side codes (stwam-server)"
              description: >-
                INTERNAL, UNKNOWN, DATA_LOSS, UNAVAILABLE, RESOURCE_EXHAUSTED and DEADLINE_EXCEEDED over all RPCs.
                Break it down with sum by (rpc, code) (rate(stwam_requests_total[5m])).
      - eval_time: 20m
        alertname: StwamQueueDepthHigh
        exp_alerts:
          - exp_labels: {severity: warning, job: stwam-server, instance: "slow:9090"}
            exp_annotations:
              summary: "slow:9090: 40 queries wait in the batcher on average"
              description: >-
                The replica is saturated (the queue rejects at 4096). Add replicas or GPUs.
      - eval_time: 20m
        alertname: StwamModelNotReady
        exp_alerts:
          - exp_labels: {severity: page, job: stwam-server, instance: "loading:9090"}
            exp_annotations:
              summary: "loading:9090: the model has not been ready for 15 minutes"
              description: >-
                Loading or warm-up is stuck or the replica is stuck draining; see its logs.
      - eval_time: 20m
        alertname: StwamTargetDown
        exp_alerts: []
      - eval_time: 20m
        alertname: StwamSessionNotFound
        exp_alerts: []
    promql_expr_test:
      - expr: stwam:act_within_objective:ratio5m
        eval_time: 20m
        exp_samples:
          - labels: 'stwam:act_within_objective:ratio5m{job="stwam-server"}'
            value: 0.5
