# Replaces the base HPA's metrics (a list without merge key: replaced whole). The HPA takes
# the largest replica count any metric asks for:
#   - requests waiting for a worker (monopair_queue_depth gauge), 2 per pod on average: a
#     pod at 1 worker + 8 queue slots starts answering 503 at 9 in flight, so scaling at 2
#     queued acts well before overload;
#   - mean queue wait over 1 min (monopair_stage_seconds{stage="queue_wait"}), 250 ms;
#   - CPU as a floor for work the queue does not see (uploads, JSON).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: monopair
  labels:
    app.kubernetes.io/name: monopair
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: monopair
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Pods
      pods:
        metric:
          name: monopair_queue_depth
        target:
          type: AverageValue
          averageValue: "2"
    - type: Pods
      pods:
        metric:
          name: monopair_queue_wait_seconds
        target:
          type: AverageValue
          averageValue: 250m
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 80
