# The one-shot Jobs, kept out of ../kustomization.yaml: a Job's pod template cannot change once created, so
# `kubectl apply -k deploy/k8s` would fail on a second run. Start them with `kubectl create -k deploy/k8s/jobs`.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: nbvh
labels:
  - pairs:
      app.kubernetes.io/part-of: nbvh
    includeSelectors: false
    includeTemplates: true
resources:
  - token-create.yaml
images:
  # Keep in step with ../kustomization.yaml.
  - name: nbvh-server
    newName: registry.example.com/nbvh/nbvh-server
