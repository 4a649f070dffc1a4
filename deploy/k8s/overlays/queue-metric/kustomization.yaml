# Autoscale on the service's own load signals instead of CPU:
#   kubectl apply -k deploy/k8s/overlays/queue-metric
# Needs Prometheus scraping the pods (annotations in the base Deployment) and
# prometheus-adapter serving custom.metrics.k8s.io with the rules in
# prometheus-adapter-rules.yaml (apply that to the adapter's namespace, or paste its rules
# into the adapter chart's rules.custom values).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - path: hpa-queue.yaml
