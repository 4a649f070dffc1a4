# prometheus-adapter configuration exposing the two per-pod metrics hpa-queue.yaml uses.
# Name and namespace follow the prometheus-adapter Helm chart's defaults; adjust to yours.
apiVersion: v1
kind: ConfigMap
metadata:
  name: prometheus-adapter
  namespace: monitoring
data:
  config.yaml: |
    rules:
      - seriesQuery: 'monopair_queue_depth{namespace!="",pod!=""}'
        resources:
          overrides:
            namespace: {resource: namespace}
            pod: {resource: pod}
        name:
          matches: "^monopair_queue_depth$"
          as: "monopair_queue_depth"
        metricsQuery: 'avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])'
      - seriesQuery: 'monopair_stage_seconds_sum{stage="queue_wait",namespace!="",pod!=""}'
        resources:
          overrides:
            namespace: {resource: namespace}
            pod: {resource: pod}
        name:
          matches: "^monopair_stage_seconds_sum$"
          as: "monopair_queue_wait_seconds"
        metricsQuery: >-
          sum(rate(monopair_stage_seconds_sum{stage="queue_wait",<<.LabelMatchers>>}[1m])) by (<<.GroupBy>>)
          / sum(rate(monopair_stage_seconds_count{stage="queue_wait",<<.LabelMatchers>>}[1m])) by (<<.GroupBy>>)
