# The nbvh service on one Docker host: server, CPU (and optionally GPU) workers, Redis, PostgreSQL, MinIO.
# Walk-through, token creation and production notes: docs/deploy.md.
#
#   docker compose -f deploy/compose.yaml up -d --build                 # server + CPU worker + backing services
#   docker compose -f deploy/compose.yaml --profile gpu up -d --build   # also the GPU worker (NVIDIA toolkit)
#   docker compose -f deploy/compose.yaml run --rm --no-deps server nbvh-server token create --tenant studio-a
#
# Every ${VAR:-default} below can be set in deploy/.env (see deploy/.env.example). The defaults are for a
# workstation: change the passwords before this listens anywhere else.

name: nbvh

# The server's settings, shared by `serve` and by one-shot `run`s of the same service (token create).
x-server-environment: &server-environment
  NBVH_SERVER_DATA_DIR: /data
  NBVH_SERVER_DATABASE_URL: postgresql+psycopg://${POSTGRES_USER:-nbvh}:${POSTGRES_PASSWORD:-nbvh-dev-password}@postgres:5432/${POSTGRES_DB:-nbvh}
  NBVH_SERVER_BLOB_URL: s3://${NBVH_BUCKET:-nbvh-blobs}/prod
  NBVH_SERVER_S3_ENDPOINT_URL: http://minio:9000
  NBVH_SERVER_BROKER_URL: redis://redis:6379/0
  NBVH_SERVER_REQUIRE_AUTH: "true"
  # The MinIO root account, for a single-host setup; give the server a bucket-scoped user in production.
  AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-nbvh-minio}
  AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:-nbvh-minio-dev-password}
  AWS_DEFAULT_REGION: ${AWS_DEFAULT_REGION:-us-east-1}

# Workers hold no database or storage credentials: each task carries presigned URLs for its asset and results.
x-worker-environment: &worker-environment
  NBVH_WORKER_BROKER_URL: redis://redis:6379/0
  NBVH_WORKER_SCRATCH_DIR: /scratch

# Hardening shared by the nbvh containers; the images run as uid 10001 and write only to volumes and /tmp.
x-nbvh-hardening: &nbvh-hardening
  read_only: true
  tmpfs:
    - /tmp
  cap_drop:
    - ALL
  security_opt:
    - no-new-privileges:true

services:
  postgres:
    image: ${POSTGRES_IMAGE:-postgres:16}
    environment:
      POSTGRES_USER: ${POSTGRES_USER:-nbvh}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-nbvh-dev-password}
      POSTGRES_DB: ${POSTGRES_DB:-nbvh}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U \"$${POSTGRES_USER}\" -d \"$${POSTGRES_DB}\""]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  redis:
    image: ${REDIS_IMAGE:-redis:7}
    # Append-only persistence: queued jobs survive a Redis restart (the broker is their only copy in flight).
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  minio:
    image: ${MINIO_IMAGE:-minio/minio}
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-nbvh-minio}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-nbvh-minio-dev-password}
    volumes:
      - minio-data:/data
    ports:
      # The console, for the operator on this host only; the S3 API stays on the compose network.
      - "127.0.0.1:9001:9001"
    restart: unless-stopped

  # One-shot: creates the blob bucket (idempotent), then exits; the server starts after it succeeded.
  minio-setup:
    image: ${MINIO_MC_IMAGE:-minio/mc}
    depends_on:
      - minio
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-nbvh-minio}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-nbvh-minio-dev-password}
      NBVH_BUCKET: ${NBVH_BUCKET:-nbvh-blobs}
    entrypoint: ["/bin/sh", "-c"]
    # Retries while MinIO is still starting (its image has no health check command to wait on).
    command:
      - >-
        tries=0;
        until mc alias set local http://minio:9000 "$${MINIO_ROOT_USER}" "$${MINIO_ROOT_PASSWORD}" >/dev/null;
        do tries=$$((tries + 1)); [ "$$tries" -ge 60 ] && exit 1; sleep 1; done;
        mc mb --ignore-existing "local/$${NBVH_BUCKET}"
    restart: "no"

  server:
    image: nbvh-server:${NBVH_TAG:-dev}
    build:
      context: ..
      dockerfile: deploy/docker/server.Dockerfile
    command: ["nbvh-server", "serve", "--host", "0.0.0.0", "--grpc-port", "50051", "--http-port", "8080"]
    environment: *server-environment
    <<: *nbvh-hardening
    volumes:
      - server-data:/data
    ports:
      - "${NBVH_GRPC_PORT:-50051}:50051"
      - "${NBVH_HTTP_PORT:-8080}:8080"
    depends_on:
      postgres:
        condition: service_healthy
      redis:
        condition: service_healthy
      minio-setup:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "python", "/opt/nbvh/grpc_health_check.py", "127.0.0.1:50051"]
      interval: 15s
      timeout: 5s
      start_period: 60s
      retries: 3
    # Lets in-flight uploads and streams finish; running jobs belong to the workers, not the server.
    stop_grace_period: 60s
    restart: unless-stopped

  worker-cpu:
    image: nbvh-worker:${NBVH_TAG:-dev}-cpu
    build:
      context: ..
      dockerfile: deploy/docker/worker.Dockerfile
      target: cpu
    command: ["nbvh-worker", "serve", "--queues", "cpu"]
    environment:
      <<: *worker-environment
      NBVH_WORKER_THREADS: ${NBVH_CPU_WORKER_THREADS:-4}
    <<: *nbvh-hardening
    volumes:
      # An anonymous volume per container: `--scale worker-cpu=N` gives each worker its own scratch.
      - /scratch
    depends_on:
      redis:
        condition: service_healthy
    # SIGTERM lets the current job finish; after this the job is killed and goes back to the queue (late ack).
    stop_grace_period: 1h
    restart: unless-stopped

  worker-gpu:
    profiles: ["gpu"]
    image: nbvh-worker:${NBVH_TAG:-dev}-gpu
    build:
      context: ..
      dockerfile: deploy/docker/worker.Dockerfile
      target: gpu
    command: ["nbvh-worker", "serve", "--queues", "gpu"]
    environment:
      <<: *worker-environment
      NBVH_WORKER_THREADS: ${NBVH_GPU_WORKER_THREADS:-8}
    <<: *nbvh-hardening
    volumes:
      - /scratch
    # PyTorch uses shared memory between threads and processes; Docker's default /dev/shm is 64 MB.
    shm_size: 2gb
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    depends_on:
      redis:
        condition: service_healthy
    stop_grace_period: 1h
    restart: unless-stopped

volumes:
  postgres-data:
  redis-data:
  minio-data:
  server-data:
