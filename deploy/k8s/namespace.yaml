# Everything of nbvh lives in this namespace (kustomization.yaml sets it on every resource).
# Pod Security "restricted" is enforced: the nbvh pods run as non-root with no privileges, so they pass; a
# PostgreSQL/Redis/MinIO run in this namespace must pass too (or go in a namespace of their own).
apiVersion: v1
kind: Namespace
metadata:
  name: nbvh
  labels:
    pod-security.kubernetes.io/enforce: restricted
    pod-security.kubernetes.io/warn: restricted
    pod-security.kubernetes.io/audit: restricted
