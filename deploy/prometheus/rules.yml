# Recording rules for the att services (names: level:metric:operation, Prometheus conventions).
# Sources: the gateway's att_* metrics (final and initial decisions, Think resolutions, fail-safe abstains,
# stage latencies, time to first action, episodes) and every service's grpc_server_* metrics.
# Checked by `promtool check rules deploy/prometheus/rules.yml` (tests/test_deploy.py).
groups:
  - name: att-routing
    rules:
      # Final decisions per second by outcome (act | abstain): what robots were told to do.
      - record: att:decisions:rate5m
        expr: sum by (decision) (rate(att_decisions_total[5m]))
      # The router MLP's first decisions (act | think | abstain), before Think resolves.
      - record: att:initial_decisions:rate5m
        expr: sum by (decision) (rate(att_initial_decisions_total[5m]))
      - record: att:act:rate5m
        expr: sum(rate(att_decisions_total{decision="act"}[5m]))
      - record: att:think:rate5m
        expr: sum(rate(att_initial_decisions_total{decision="think"}[5m]))
      - record: att:abstain:rate5m
        expr: sum(rate(att_decisions_total{decision="abstain"}[5m]))
      # Share of episodes that end in Abstain (0..1); no traffic -> no sample rather than NaN.
      - record: att:abstain:ratio_rate5m
        expr: |
          sum(rate(att_decisions_total{decision="abstain"}[5m]))
            / (sum(rate(att_decisions_total[5m])) > 0)
      # Share of first decisions that were Think (0..1).
      - record: att:think:ratio_rate5m
        expr: |
          sum(rate(att_initial_decisions_total{decision="think"}[5m]))
            / (sum(rate(att_initial_decisions_total[5m])) > 0)
      # How Think resolved (act | abstain), per second.
      - record: att:think_resolutions:rate5m
        expr: sum by (resolution) (rate(att_think_resolutions_total[5m]))
      # Abstains forced by an unavailable or late downstream service (never Act without evidence).
      - record: att:failsafe_abstains:rate5m
        expr: sum by (reason) (rate(att_failsafe_abstains_total[5m]))
      - record: att:episodes:rate5m
        expr: sum by (outcome) (rate(att_episodes_total[5m]))

  - name: att-latency
    rules:
      # Time to first action of acting episodes (StartEpisode up to the first chunk), seconds.
      - record: att:time_to_first_action_seconds:p50_5m
        expr: histogram_quantile(0.50, sum by (le) (rate(att_time_to_first_action_seconds_bucket[5m])))
      - record: att:time_to_first_action_seconds:p95_5m
        expr: histogram_quantile(0.95, sum by (le) (rate(att_time_to_first_action_seconds_bucket[5m])))
      - record: att:time_to_first_action_seconds:p99_5m
        expr: histogram_quantile(0.99, sum by (le) (rate(att_time_to_first_action_seconds_bucket[5m])))
      - record: att:time_to_first_action_seconds:mean_5m
        expr: |
          sum(rate(att_time_to_first_action_seconds_sum[5m]))
            / (sum(rate(att_time_to_first_action_seconds_count[5m])) > 0)
      # Gateway time per stage (embed, score, route, think, policy, total), seconds.
      - record: att:stage_duration_seconds:p50_5m
        expr: histogram_quantile(0.50, sum by (le, stage) (rate(att_stage_duration_seconds_bucket[5m])))
      - record: att:stage_duration_seconds:p95_5m
        expr: histogram_quantile(0.95, sum by (le, stage) (rate(att_stage_duration_seconds_bucket[5m])))
      - record: att:stage_duration_seconds:p99_5m
        expr: histogram_quantile(0.99, sum by (le, stage) (rate(att_stage_duration_seconds_bucket[5m])))

  - name: att-grpc
    rules:
      # RPCs completed per second, per service job, method and status code.
      - record: att:grpc_server_handled:rate5m
        expr: sum by (job, grpc_service, grpc_method, grpc_code) (rate(grpc_server_handled_total[5m]))
      # Share of RPCs that did not end OK, per job (0..1).
      - record: att:grpc_server_errors:ratio_rate5m
        expr: |
          sum by (job) (rate(grpc_server_handled_total{grpc_code!="OK"}[5m]))
            / (sum by (job) (rate(grpc_server_handled_total[5m])) > 0)
      - record: att:grpc_server_handling_seconds:p99_5m
        expr: |
          histogram_quantile(0.99,
            sum by (le, job, grpc_service, grpc_method) (rate(grpc_server_handling_seconds_bucket[5m])))

  - name: att-alerts
    rules:
      - alert: AttServiceDown
        expr: up{job=~"att-.*"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.job }} metrics endpoint {{ $labels.instance }} is down"
      # Everything abstains while episodes keep coming: usually a wrong or bootstrap bundle, or a dead peer.
      - alert: AttAllEpisodesAbstain
        expr: att:abstain:ratio_rate5m > 0.95 and on () sum(rate(att_decisions_total[5m])) > 0.01
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "over 95% of episodes abstain ({{ $value | humanizePercentage }})"
