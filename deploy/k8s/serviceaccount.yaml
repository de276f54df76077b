# The nbvh pods never call the Kubernetes API: no token is mounted into them.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: nbvh
automountServiceAccountToken: false
