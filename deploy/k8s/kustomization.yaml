# monopair on Kubernetes: kubectl apply -k deploy/k8s   (the base: CPU autoscaling)
#                         kubectl apply -k deploy/k8s/overlays/queue-metric
# The overlay swaps the CPU autoscaler for one on the service's own queue gauges, served by
# prometheus-adapter (see docs/deploy.md).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - base
