# Alert and recording rules for stwam-server. Metric names are the ones server/metrics.cc exports
# (tests/deploy checks that every stwam_* name used here exists). Thresholds are starting points:
# tune the latency objective to the deployment (it must be a bucket boundary of
# stwam_request_duration_seconds: 0.001 0.002 0.005 0.01 0.02 0.05 0.1 0.2 0.5 1 2 5 10).
groups:
  - name: stwam-recording
    interval: 30s
    rules:
      # Action queries: unary Act and Act messages on StreamSession.
      - record: stwam:act_requests:rate5m
        expr: sum by (job) (rate(stwam_request_duration_seconds_count{rpc=~"Act|StreamSession/Act"}[5m]))
      - record: stwam:act_latency_seconds:p99_5m
        expr: >
          histogram_quantile(0.99, sum by (job, le)
          (rate(stwam_request_duration_seconds_bucket{rpc=~"Act|StreamSession/Act", code="OK"}[5m])))
      # Share of successful action queries answered within the 500 ms objective.
      - record: stwam:act_within_objective:ratio5m
        expr: >
          sum by (job) (rate(stwam_request_duration_seconds_bucket{rpc=~"Act|StreamSession/Act", code="OK", le="0.5"}[5m]))
          /
          sum by (job) (rate(stwam_request_duration_seconds_count{rpc=~"Act|StreamSession/Act", code="OK"}[5m]))
      # Server-side failures: codes that are the server's fault or its capacity's, not the caller's.
      - record: stwam:request_errors:ratio5m
        expr: >
          sum by (job) (rate(stwam_requests_total{code=~"INTERNAL|UNKNOWN|DATA_LOSS|UNAVAILABLE|RESOURCE_EXHAUSTED|DEADLINE_EXCEEDED"}[5m]))
          /
          sum by (job) (rate(stwam_requests_total[5m]))

  - name: stwam-alerts
    rules:
      - alert: StwamActLatencyObjective
        expr: stwam:act_within_objective:ratio5m < 0.99 and stwam:act_requests:rate5m > 0.1
        for: 10m
        labels:
          severity: page
        annotations:
          summary: "Fewer than 99% of action queries finish within 500 ms ({{ $labels.job }})"
          description: "{{ $value | humanizePercentage }} within 500 ms over 5 minutes. Check the per-stage latency
            panel (stwam_inference_duration_seconds), the queue wait and the batch size; add replicas if the
            queue is the cause."

      - alert: StwamActLatencyP99High
        expr: stwam:act_latency_seconds:p99_5m > 1 and stwam:act_requests:rate5m > 0.1
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Act p99 latency is {{ $value | humanizeDuration }} ({{ $labels.job }})"

      - alert: StwamErrorRateHigh
        expr: stwam:request_errors:ratio5m > 0.01
        for: 5m
        labels:
          severity: page
        annotations:
          summary: "{{ $value | humanizePercentage }} of RPCs fail with server-side codes ({{ $labels.job }})"
          description: "INTERNAL, UNKNOWN, DATA_LOSS, UNAVAILABLE, RESOURCE_EXHAUSTED and DEADLINE_EXCEEDED over all
            RPCs. Break it down with sum by (rpc, code) (rate(stwam_requests_total[5m]))."

      # Sessions live on one replica; a burst of NOT_FOUND on per-session calls usually means the proxy
      # lost session affinity (clients not sending x-stwam-session, or a proxy without consistent hashing).
      - alert: StwamSessionNotFound
        expr: sum by (job) (rate(stwam_requests_total{rpc=~"Act|PushFrames|ResetSession|StreamSession/.*", code="NOT_FOUND"}[5m])) > 0.1
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanize }}/s per-session calls answer NOT_FOUND ({{ $labels.job }})"
          description: Check that clients send x-stwam-session and that the proxy hashes on it.

      - alert: StwamQueueDepthHigh
        expr: max by (job, instance) (avg_over_time(stwam_queue_depth[5m])) > 32
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.instance }}: {{ $value | humanize }} queries wait in the batcher on average"
          description: The replica is saturated (the queue rejects at 4096). Add replicas or GPUs.

      - alert: StwamModelNotReady
        expr: stwam_model_ready == 0
        for: 15m
        labels:
          severity: page
        annotations:
          summary: "{{ $labels.instance }}: the model has not been ready for 15 minutes"
          description: Loading or warm-up is stuck or the replica is stuck draining; see its logs.

      - alert: StwamTargetDown
        expr: up{job="stwam-server"} == 0
        for: 5m
        labels:
          severity: page
        annotations:
          summary: "{{ $labels.instance }}: the metrics endpoint does not answer"
