#!/usr/bin/env bash
# Create .venv and install nbvh for development (editable, every extra: .[all,test]; native extensions and protobuf
# modules are built) with its test tools.
# Re-running is cheap: the install is skipped while the build inputs are unchanged.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if ! "$PYTHON" -c 'import sys; assert sys.version_info >= (3, 10)' 2>/dev/null; then
  echo "nbvh needs Python >= 3.10 (found: $("$PYTHON" --version 2>&1))" >&2
  exit 1
fi
# System packages the native extensions build against: a C++17 compiler (required) and OpenSubdiv (libosd-dev:
# subdivision surfaces; without it they import as their control cage, with a warning), and the console tests'
# browser. Installed when root.
OSD_HEADER=/usr/include/opensubdiv/far/topologyRefiner.h
# Chromium: the web console's browser tests drive it (tests/server/console, docs/console.md).
missing=()
command -v c++ >/dev/null 2>&1 || missing+=(g++)
[ -f "$OSD_HEADER" ] || missing+=(libosd-dev)
command -v chromium >/dev/null 2>&1 || missing+=(chromium)
if [ ${#missing[@]} -gt 0 ] && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
fi
if ! command -v c++ >/dev/null 2>&1; then
  echo "nbvh needs a C++17 compiler (g++ or clang++) for its native extensions" >&2
  exit 1
fi
if [ ! -f "$OSD_HEADER" ]; then
  echo "note: OpenSubdiv (libosd-dev) is not installed: USD subdivision surfaces will import as their control" \
    "cage (apt-get install libosd-dev, then re-run this script)" >&2
fi
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
# Everything that changes what the install produces.
stamp_inputs=$( (ls "$OSD_HEADER" 2>/dev/null || true; cat pyproject.toml setup.py $(find proto worker client server -name '*.proto' -o -name '*.cpp' -o -name '*.h' -o -name '*.hpp' -o -name '*.inc' | sort)) | sha256sum | cut -c1-16)
stamp=.venv/.nbvh-installed-$stamp_inputs
native=nbvh.worker.bvh._sah,nbvh.worker.engine._hashgrid_cpu
[ -f "$OSD_HEADER" ] && native+=,nbvh.worker.assets._subdivision
if [ ! -f "$stamp" ] || ! .venv/bin/python -c "import ${native//,/, }, nbvh.proto.manifest" 2>/dev/null; then
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e '.[all,test]'  # the SDK and every extra (README.md, "Install")
  rm -f .venv/.nbvh-installed-*
  touch "$stamp"
fi
# The web console (server/console, served at /ui): npm ci when the lock file changed, npm run build when its
# sources did. Without npm the server answers /ui with a 503 saying how to build it (docs/console.md).
CONSOLE=server/console
if command -v npm >/dev/null 2>&1; then
  lock=$(sha256sum "$CONSOLE/package-lock.json" | cut -c1-16)
  if [ ! -f "$CONSOLE/node_modules/.nbvh-lock-$lock" ]; then
    (cd "$CONSOLE" && npm ci --no-audit --no-fund --loglevel=error)
    touch "$CONSOLE/node_modules/.nbvh-lock-$lock"
  fi
  sources=$(cd "$CONSOLE" && cat package-lock.json index.html vite.config.ts tsconfig.json $(find src -type f | sort) | sha256sum | cut -c1-16)
  if [ ! -f "$CONSOLE/dist/index.html" ] || [ ! -f "$CONSOLE/node_modules/.nbvh-build-$sources" ]; then
    if ! built=$(cd "$CONSOLE" && npm run --silent build 2>&1); then
      echo "$built" >&2  # tsc writes its errors to stdout
      echo "the web console (server/console) did not build" >&2
      exit 1
    fi
    rm -f "$CONSOLE"/node_modules/.nbvh-build-*
    touch "$CONSOLE/node_modules/.nbvh-build-$sources"
  fi
else
  echo "note: npm is not installed: the web console (/ui) is not built (install Node.js >= 20.19 with npm, then" \
    "re-run this script)" >&2
fi
