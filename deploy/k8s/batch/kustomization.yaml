apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - job.yaml
images:
  - name: monopair
    newName: localhost/monopair  # your registry's copy of the image build_image.sh builds
    newTag: dev
