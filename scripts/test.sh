#!/usr/bin/env bash
# Install whatever is missing, run scripts/check.sh (lint, formatting, types, the fast tests), build the native
# runtime, then run every test (pytest arguments pass through, e.g. -m "not slow"). With CI=true the C++ tests also
# run under AddressSanitizer + UBSan. For the inner loop, scripts/check.sh alone.
set -euo pipefail
cd "$(dirname "$0")/.."
# Where the time goes, in every log (CI's limit is on the whole run).
phase() { echo "== test.sh: $* (at ${SECONDS}s)" >&2; }
phase "bootstrap"
scripts/bootstrap.sh
phase "check (lint, formatting, types, fast tests)"
scripts/check.sh  # fails in a minute or two on what would otherwise fail after the whole run
phase "services"
scripts/install_services.sh  # PostgreSQL, Redis, MinIO: started on loopback by the distributed-mode tests
export NBVH_TEST_ASSETS=${NBVH_TEST_ASSETS:-../shared/assets}
if [ -f client/runtime/CMakeLists.txt ]; then
  phase "native runtime"
  scripts/build_runtime.sh build/runtime Release
  # A small trained bundle for the C++ tests that need a real network (the Embree adapter's).
  if [ ! -f build/test-bundles/sample_scene.nbvh ]; then
    .venv/bin/nbvh-worker sample-asset build/test-bundles/sample >/dev/null
    .venv/bin/nbvh-worker -q compress build/test-bundles/sample/sample_scene.glb \
      -o build/test-bundles/sample_scene.nbvh --preset tiny --steps 120 >/dev/null
  fi
  export NBVH_TEST_BUNDLE=$PWD/build/test-bundles/sample_scene.nbvh
  ctest --test-dir build/runtime --output-on-failure
  if [ "${CI:-}" = "true" ]; then
    phase "native runtime under ASan/UBSan"
    scripts/build_runtime.sh build/runtime-sanitize Debug -DNBVH_SANITIZE=ON
    ASAN_OPTIONS=detect_leaks=1 ctest --test-dir build/runtime-sanitize --output-on-failure
    # The runtime benchmark, short (a few seconds): it must keep running, and it fails when the native runtime's
    # hits drift from the reference's.
    .venv/bin/python bench/runtime.py build/test-bundles/sample_scene.nbvh build/test-bundles/sample/sample_scene.glb \
      --rays 4096 --repeat 2 --out bench/results/runtime_ci.json
  fi
  export NBVH_RUNTIME_BUILD=build/runtime
fi
phase "pytest"
durations=()
[ "${CI:-}" = "true" ] && durations=(--durations=40)
exec .venv/bin/python -m pytest "${durations[@]}" "$@"
