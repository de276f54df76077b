# TEMPLATE: every value below is a placeholder (REPLACE_ME). Put real values in before applying, or, better,
# delete this file from kustomization.yaml and create the Secrets from your secret manager or with
# `kubectl create secret generic ...` (docs/deploy.md, "Secrets"). The names and keys are what the
# Deployments and the KEDA TriggerAuthentication read.
apiVersion: v1
kind: Secret
metadata:
  name: nbvh-database
type: Opaque
stringData:
  # SQLAlchemy URL of the job store (read by the server only).
  url: postgresql+psycopg://nbvh:REPLACE_ME@postgres:5432/nbvh
---
apiVersion: v1
kind: Secret
metadata:
  name: nbvh-s3
type: Opaque
stringData:
  # Object storage credentials (read by the server only: workers use presigned URLs).
  AWS_ACCESS_KEY_ID: REPLACE_ME
  AWS_SECRET_ACCESS_KEY: REPLACE_ME
---
apiVersion: v1
kind: Secret
metadata:
  name: nbvh-broker
type: Opaque
stringData:
  # Celery broker and event stream, for the server and the workers. redis://:PASSWORD@HOST:6379/0
  url: redis://:REPLACE_ME@redis:6379/0
  # The same Redis for KEDA, which polls the queue lengths from its own namespace: hence a fully qualified
  # host:port, and the password on its own.
  redis-address: redis.nbvh.svc.cluster.local:6379
  redis-password: REPLACE_ME
---
apiVersion: v1
kind: Secret
metadata:
  name: nbvh-api-token
type: Opaque
stringData:
  # A bearer token for clients running in the cluster (their NBVH_TOKEN). Filled in after the first
  # `nbvh-server token create` (docs/deploy.md, "API tokens"); the server itself never reads it.
  token: REPLACE_ME
