#!/usr/bin/env bash
# Install whatever is missing, then run every test (pass pytest arguments through, e.g. -m "not slow").
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
export NBVH_TEST_ASSETS=${NBVH_TEST_ASSETS:-../shared/assets}
exec .venv/bin/python -m pytest "$@"
