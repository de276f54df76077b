#!/usr/bin/env bash
# The main job on the embedded default: generate the sample asset, compress it, query the bundle, print a summary.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
exec .venv/bin/nbvh-worker demo --out out/demo "$@"
