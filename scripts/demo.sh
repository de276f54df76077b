#!/usr/bin/env bash
# The main job, the whole product on the embedded default: start the server (SQLite, local blobs, a worker
# process), submit the sample asset with upload and training progress, download the bundle, query it, print a
# summary. Arguments pass through to `nbvh-server demo` (e.g. --preset tiny, -q).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
if [ -f client/runtime/CMakeLists.txt ] && [ ! -f build/runtime/libnbvh_runtime.so ]; then
  scripts/build_runtime.sh build/runtime Release >/dev/null  # the query's fast path
fi
rm -rf out/demo/server  # a fresh embedded server each run (otherwise the identical job is answered from cache)
exec .venv/bin/nbvh-server demo --out out/demo "$@"
