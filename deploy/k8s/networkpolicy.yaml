# Ingress rules for the nbvh pods only (other pods of the namespace, e.g. an in-namespace PostgreSQL, keep
# their own). Egress stays open: workers fetch and upload through presigned URLs wherever the bucket lives.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: nbvh-server-ingress
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: nbvh
      app.kubernetes.io/component: server
  policyTypes: ["Ingress"]
  ingress:
    # Clients (gRPC, REST), load balancers, probes and Prometheus: the server's two ports, from anywhere.
    - ports:
        - port: 50051
          protocol: TCP
        - port: 8080
          protocol: TCP
---
# Workers serve nothing: no ingress at all.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: nbvh-worker-deny-ingress
spec:
  podSelector:
    matchExpressions:
      - key: app.kubernetes.io/component
        operator: In
        values: ["worker-gpu", "worker-cpu"]
  policyTypes: ["Ingress"]
