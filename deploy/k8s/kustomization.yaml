# The nbvh service on Kubernetes: `kubectl apply -k deploy/k8s` (after editing secrets.yaml or replacing it,
# and setting the image names below). Needs KEDA 2.x installed in the cluster for the ScaledObjects and the
# TriggerAuthentication, and the NVIDIA device plugin for nvidia.com/gpu. docs/deploy.md walks through it.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: nbvh
labels:
  # On every object and pod template, but not on selectors (those are immutable once a Deployment exists).
  - pairs:
      app.kubernetes.io/part-of: nbvh
    includeSelectors: false
    includeTemplates: true
resources:
  - namespace.yaml
  - serviceaccount.yaml
  - configmap.yaml
  - secrets.yaml
  - server.yaml
  - worker-gpu.yaml
  - worker-cpu.yaml
  - keda-auth.yaml
  - networkpolicy.yaml
images:
  # Where your registry keeps the images built from deploy/docker/ (the tags in the manifests stay:
  # `kustomize edit set image nbvh-server=REGISTRY/nbvh-server:TAG` changes both).
  - name: nbvh-server
    newName: registry.example.com/nbvh/nbvh-server
  - name: nbvh-worker
    newName: registry.example.com/nbvh/nbvh-worker
