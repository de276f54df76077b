#!/usr/bin/env bash
# Install whatever is missing, build the native runtime, then run every test (pytest arguments pass through,
# e.g. -m "not slow"). With CI=true the C++ tests also run under AddressSanitizer + UBSan.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
export NBVH_TEST_ASSETS=${NBVH_TEST_ASSETS:-../shared/assets}
if [ -f client/runtime/CMakeLists.txt ]; then
  scripts/build_runtime.sh build/runtime Release
  ctest --test-dir build/runtime --output-on-failure
  if [ "${CI:-}" = "true" ]; then
    scripts/build_runtime.sh build/runtime-sanitize Debug -DNBVH_SANITIZE=ON
    ASAN_OPTIONS=detect_leaks=1 ctest --test-dir build/runtime-sanitize --output-on-failure
  fi
  export NBVH_RUNTIME_BUILD=build/runtime
fi
exec .venv/bin/python -m pytest "$@"
