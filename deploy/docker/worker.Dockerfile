# syntax=docker/dockerfile:1
# nbvh-worker: takes jobs from the broker (Celery over Redis), trains one bundle at a time. docs/deploy.md.
#
# Two targets from one file (from the repository root):
#   docker build -f deploy/docker/worker.Dockerfile --target gpu -t nbvh-worker:0.1.0-gpu .   # CUDA, the default
#   docker build -f deploy/docker/worker.Dockerfile --target cpu -t nbvh-worker:0.1.0-cpu .   # no GPU needed
# BuildKit builds only the stages the chosen target needs.
#
# Build arguments:
#   CUDA_BASE_IMAGE       base of the gpu target; its CUDA version must not be newer than the nodes' driver supports
#   TORCH_CUDA_INDEX_URL  torch wheels for the gpu target (cu126 = CUDA 12.6); keep it in step with CUDA_BASE_IMAGE
#   CPU_BASE_IMAGE        base of the cpu target
#   TORCH_CPU_INDEX_URL   torch wheels for the cpu target
#   TORCH_VERSION         e.g. 2.5.1 to pin torch; empty = the newest the index has
#   PYTHON_VERSION        Python of the gpu target (installed by uv: Ubuntu 22.04 ships 3.10)
#   UV_VERSION            the uv release that installs it
#   NBVH_EXTRAS           extras of the nbvh package (README.md, "Install"): the engine, as a distributed worker

# The "base" flavour on purpose: torch's CUDA wheels bring their own cuDNN, cuBLAS and CUDA runtime as pip
# packages, so a cudnn-runtime base would only add a second, unused copy (several GB). The base image still sets
# NVIDIA_VISIBLE_DEVICES / NVIDIA_DRIVER_CAPABILITIES and NVIDIA_REQUIRE_CUDA, so the NVIDIA container toolkit
# mounts the driver and refuses to start on a driver too old for this CUDA.
ARG CUDA_BASE_IMAGE=nvidia/cuda:12.6.3-base-ubuntu22.04
ARG CPU_BASE_IMAGE=python:3.11-slim-bookworm
ARG UV_VERSION=0.13.8

FROM ghcr.io/astral-sh/uv:${UV_VERSION} AS uv

# ---- cpu-build: venv with CPU torch and nbvh ----
FROM ${CPU_BASE_IMAGE} AS cpu-build
RUN apt-get update \
 && apt-get install -y --no-install-recommends g++ \
 && rm -rf /var/lib/apt/lists/*
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
ARG TORCH_CPU_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_VERSION=
# torch first, from its own index: `pip install .` then keeps it instead of taking PyPI's default CUDA build.
RUN pip install --index-url "${TORCH_CPU_INDEX_URL}" "torch${TORCH_VERSION:+==${TORCH_VERSION}}"
WORKDIR /src
COPY pyproject.toml setup.py README.md ./
COPY proto/ proto/
COPY client/ client/
COPY worker/ worker/
COPY server/ server/
ARG NBVH_EXTRAS=[engine,distributed]
# DL3013 (pin pip versions) does not apply: this installs the project itself from /src.
# hadolint ignore=DL3013
RUN pip install ".${NBVH_EXTRAS}" \
 && nbvh-worker --help >/dev/null

# ---- gpu-build: the same on the CUDA base, with a uv-managed CPython (relocatable, copied to the runtime) ----
FROM ${CUDA_BASE_IMAGE} AS gpu-build
COPY --from=uv /uv /usr/local/bin/uv
RUN apt-get update \
 && apt-get install -y --no-install-recommends g++ ca-certificates \
 && rm -rf /var/lib/apt/lists/*
ENV UV_PYTHON_INSTALL_DIR=/opt/python \
    UV_PYTHON_PREFERENCE=only-managed \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
ARG PYTHON_VERSION=3.11
# --seed puts pip into the venv, so the install below is the same command as in cpu-build.
RUN uv python install "${PYTHON_VERSION}" \
 && uv venv --seed --python "${PYTHON_VERSION}" /opt/venv
ENV PATH=/opt/venv/bin:$PATH
ARG TORCH_CUDA_INDEX_URL=https://download.pytorch.org/whl/cu126
ARG TORCH_VERSION=
RUN pip install --index-url "${TORCH_CUDA_INDEX_URL}" "torch${TORCH_VERSION:+==${TORCH_VERSION}}"
WORKDIR /src
COPY pyproject.toml setup.py README.md ./
COPY proto/ proto/
COPY client/ client/
COPY worker/ worker/
COPY server/ server/
ARG NBVH_EXTRAS=[engine,distributed]
# DL3013 (pin pip versions) does not apply: this installs the project itself from /src.
# hadolint ignore=DL3013
RUN pip install ".${NBVH_EXTRAS}" \
 && nbvh-worker --help >/dev/null

# ---- cpu: runtime of the CPU worker ----
FROM ${CPU_BASE_IMAGE} AS cpu
# tini as PID 1 forwards SIGTERM to the worker (it finishes its current job, then exits) and reaps the job
# processes it starts; libgomp1 is the OpenMP runtime of the native extensions.
RUN apt-get update \
 && apt-get install -y --no-install-recommends tini libgomp1 \
 && rm -rf /var/lib/apt/lists/*
# Fixed numeric uid/gid: Kubernetes' runAsNonRoot can check it, fsGroup-owned volumes match.
RUN groupadd --system --gid 10001 nbvh \
 && useradd --system --uid 10001 --gid nbvh --home-dir /home/nbvh --create-home --shell /usr/sbin/nologin nbvh \
 && mkdir -p /scratch \
 && chown nbvh:nbvh /scratch
COPY --from=cpu-build /opt/venv /opt/venv
# Caches in /tmp: the root filesystem can be read-only. Scratch is where assets are unpacked and bundles built.
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    XDG_CACHE_HOME=/tmp/cache \
    NBVH_WORKER_SCRATCH_DIR=/scratch
USER 10001:10001
WORKDIR /home/nbvh
ENTRYPOINT ["tini", "--"]
CMD ["nbvh-worker", "serve", "--queues", "cpu"]

# ---- gpu: runtime of the GPU worker (the default target: last in the file) ----
FROM ${CUDA_BASE_IMAGE} AS gpu
# ca-certificates: the worker fetches assets and uploads bundles over HTTPS (presigned URLs).
RUN apt-get update \
 && apt-get install -y --no-install-recommends tini libgomp1 ca-certificates \
 && rm -rf /var/lib/apt/lists/*
RUN groupadd --system --gid 10001 nbvh \
 && useradd --system --uid 10001 --gid nbvh --home-dir /home/nbvh --create-home --shell /usr/sbin/nologin nbvh \
 && mkdir -p /scratch \
 && chown nbvh:nbvh /scratch
# The venv's interpreter is a symlink into /opt/python: both are copied, to the same paths.
COPY --from=gpu-build /opt/python /opt/python
COPY --from=gpu-build /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    XDG_CACHE_HOME=/tmp/cache \
    NBVH_WORKER_SCRATCH_DIR=/scratch
USER 10001:10001
WORKDIR /home/nbvh
ENTRYPOINT ["tini", "--"]
CMD ["nbvh-worker", "serve", "--queues", "gpu"]
