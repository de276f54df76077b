# syntax=docker/dockerfile:1
# nbvh-server: the gRPC (:50051) and REST (:8080) front of the compression service. docs/deploy.md has the how-to.
#
#   docker build -f deploy/docker/server.Dockerfile -t nbvh-server:0.1.0 .        (from the repository root)
#
# Build arguments:
#   PYTHON_IMAGE     base of both stages (the venv is copied between them, so they must be the same image)
#   TORCH_INDEX_URL  where torch comes from; the CPU index by default (see below)
#   TORCH_VERSION    e.g. 2.5.1 to pin torch; empty = the newest the index has
#   NBVH_EXTRAS      extras of the nbvh package (README.md, "Install"): the service, embedded or distributed
#   NODE_IMAGE       builds the web console (server/console, docs/console.md); Vite 8 needs Node.js 20.19 or later

ARG PYTHON_IMAGE=python:3.11-slim-bookworm
ARG NODE_IMAGE=node:20-bookworm-slim

# ---- console: the web console's static build (served at /ui); only its dist/ leaves this stage ----
FROM ${NODE_IMAGE} AS console
WORKDIR /console
COPY server/console/package.json server/console/package-lock.json ./
RUN npm ci --no-audit --no-fund
COPY server/console/ ./
RUN npm run build

# ---- build: a virtual environment with nbvh installed (native extensions and protobuf modules compiled here) ----
FROM ${PYTHON_IMAGE} AS build
# g++ builds the pybind11 extensions; it stays in this stage only.
RUN apt-get update \
 && apt-get install -y --no-install-recommends g++ \
 && rm -rf /var/lib/apt/lists/*
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# nbvh depends on torch, but the server never trains: PyPI's default Linux torch pulls several GB of CUDA
# libraries, the CPU wheels do not. Installing torch first makes `pip install .` keep it.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_VERSION=
RUN pip install --index-url "${TORCH_INDEX_URL}" "torch${TORCH_VERSION:+==${TORCH_VERSION}}"
WORKDIR /src
# Only what the package build reads (.dockerignore keeps the rest, including local build outputs, away).
COPY pyproject.toml setup.py README.md ./
COPY proto/ proto/
COPY client/ client/
COPY worker/ worker/
COPY server/ server/
# The console's build is package data of nbvh.server (setup.py): in place before the install.
COPY --from=console /console/dist server/console/dist
ARG NBVH_EXTRAS=[server,distributed]
# A regular (not editable) install: the venv must not point back into /src, which the runtime stage lacks.
# DL3013 (pin pip versions) does not apply: this installs the project itself from /src.
# hadolint ignore=DL3013
RUN pip install ".${NBVH_EXTRAS}" \
 && nbvh-server --help >/dev/null

# ---- runtime: the venv, tini and an unprivileged user; no compiler ----
FROM ${PYTHON_IMAGE} AS runtime
# tini runs as PID 1: it forwards SIGTERM to the server (graceful stop) and reaps the processes that the
# embedded dispatcher starts when no broker is configured. libgomp1 is the OpenMP runtime the native extensions use.
RUN apt-get update \
 && apt-get install -y --no-install-recommends tini libgomp1 \
 && rm -rf /var/lib/apt/lists/*
# A fixed numeric uid/gid, so Kubernetes' runAsNonRoot can verify it and fsGroup-owned volumes match.
RUN groupadd --system --gid 10001 nbvh \
 && useradd --system --uid 10001 --gid nbvh --home-dir /home/nbvh --create-home --shell /usr/sbin/nologin nbvh \
 && mkdir -p /data \
 && chown nbvh:nbvh /data
COPY --from=build /opt/venv /opt/venv
COPY deploy/docker/grpc_health_check.py /opt/nbvh/grpc_health_check.py
# Caches go to /tmp so the root filesystem can be mounted read-only (Kubernetes readOnlyRootFilesystem).
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    XDG_CACHE_HOME=/tmp/cache \
    NBVH_SERVER_DATA_DIR=/data
USER 10001:10001
WORKDIR /home/nbvh
EXPOSE 50051 8080
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
  CMD ["python", "/opt/nbvh/grpc_health_check.py", "127.0.0.1:50051"]
ENTRYPOINT ["tini", "--"]
# Off loopback the server needs API tokens (or NBVH_SERVER_REQUIRE_AUTH=true): see docs/deploy.md.
CMD ["nbvh-server", "serve", "--host", "0.0.0.0", "--grpc-port", "50051", "--http-port", "8080"]
