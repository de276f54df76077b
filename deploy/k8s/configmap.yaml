# Non-secret settings of the server, loaded into its environment with envFrom (every key is an NBVH_SERVER_*
# setting of server/config.py or an AWS_* variable of boto3). Credentials live in secrets.yaml.
apiVersion: v1
kind: ConfigMap
metadata:
  name: nbvh-server-config
data:
  # Scratch for uploads in flight and job staging; an emptyDir (see server.yaml), never the blobs' home.
  NBVH_SERVER_DATA_DIR: /data
  # Bucket and prefix of uploads, bundles and reports. The bucket must exist (docs/deploy.md).
  NBVH_SERVER_BLOB_URL: s3://nbvh-blobs/prod
  # For MinIO or another S3-compatible store; remove the key for AWS S3.
  NBVH_SERVER_S3_ENDPOINT_URL: http://minio:9000
  AWS_DEFAULT_REGION: us-east-1
  # Off loopback every call needs a bearer token, even before the first token exists.
  NBVH_SERVER_REQUIRE_AUTH: "true"
  # Queue of jobs whose spec names no device: "cpu" or "gpu".
  NBVH_SERVER_DEFAULT_QUEUE: cpu
