apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: monopair
  labels:
    app.kubernetes.io/name: monopair
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: monopair
