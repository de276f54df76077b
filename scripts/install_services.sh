#!/usr/bin/env bash
# The servers the distributed-mode tests start on loopback: PostgreSQL and Redis from Debian's packages (when
# running as root with apt), MinIO built from its Go module into build/tools/bin (no binary release can be
# fetched here). Idempotent: what is present is left alone. Tests that need a missing one skip, saying so.
set -euo pipefail
cd "$(dirname "$0")/.."
missing=()
compgen -G '/usr/lib/postgresql/*/bin/initdb' >/dev/null || missing+=(postgresql)
command -v redis-server >/dev/null || missing+=(redis-server)
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "install_services: ${missing[*]} missing (needs root and apt); the tests that use them will skip" >&2
  fi
fi
MINIO_VERSION=v0.0.0-20260212201848-7aac2a2c5b7c
if [ ! -x build/tools/bin/minio ]; then
  if command -v go >/dev/null; then
    mkdir -p build/tools/bin
    echo "building MinIO $MINIO_VERSION from its Go module (a few minutes, once)" >&2
    GOBIN="$PWD/build/tools/bin" GOFLAGS=-trimpath go install "github.com/minio/minio@$MINIO_VERSION"
  else
    echo "install_services: no Go toolchain, MinIO not built; the S3 tests will skip" >&2
  fi
fi
