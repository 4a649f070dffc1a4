# CPU-based autoscaling (needs metrics-server). Utilisation is relative to the CPU request
# (2 cores): the service saturates its cores before it queues, so ~70% CPU leaves headroom
# for a burst while a new pod starts (~startup probe time). For scaling on the service's own
# queue instead, use ../overlays/queue-metric.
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
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 30
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
