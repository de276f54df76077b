#!/usr/bin/env bash
# The Blender test environment: a virtual environment of its own (build/blender-venv, or $1) with Blender as a
# Python module (bpy, from the package registry) and the nbvh SDK's few run-time dependencies, kept apart from
# .venv so that the main environment stays lean (bpy is some 400 MB). The SDK itself is not installed into it: a
# folder build/blender-venv/nbvh-sdk holds nbvh/client and nbvh/proto as links to this checkout, which is what the
# add-on's "SDK folder" preference points at, as a studio's shared site-packages folder would be.
# Idempotent: a complete environment (its stamp matches) is left as it is. Prints the seconds it took.
# Exit 3 (and a line saying why) when bpy cannot be installed on this machine's Python.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${1:-build/blender-venv}
BPY_VERSION=${NBVH_BPY_VERSION:-5.0.1}
PY=${NBVH_BLENDER_PYTHON:-.venv/bin/python}
# The same versions as the main environment where the SDK's generated protobuf modules demand it.
pin() { "$PY" -c "import importlib.metadata as m; print('$1==' + m.version('$1'))" 2>/dev/null || echo "$1"; }
REQS=("bpy==$BPY_VERSION" "$(pin grpcio)" "$(pin protobuf)" "$(pin onnxruntime)" "$(pin pillow)" "$(pin grpcio-status)")
STAMP="$VENV/.nbvh-blender-env"
WANT="${REQS[*]}"
start=$SECONDS
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$WANT" ] && [ -x "$VENV/bin/python" ] &&
  "$VENV/bin/python" -c "import grpc, google.rpc, onnxruntime, PIL, numpy" 2>/dev/null; then
  echo "blender env: $VENV up to date ($WANT)" >&2
  exit 0
fi
version=$("$PY" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
if [ "$version" != "3.11" ]; then
  echo "blender env: bpy $BPY_VERSION needs Python 3.11, $PY is $version" >&2
  exit 3
fi
rm -rf "$VENV"
"$PY" -m venv "$VENV"  # its pip comes from the interpreter's own bundled wheel (ensurepip), no download
PIP=("$VENV/bin/python" -m pip)
if ! "${PIP[@]}" install -q --disable-pip-version-check --only-binary=:all: "${REQS[@]}"; then
  echo "blender env: bpy $BPY_VERSION could not be installed for Python $version here" >&2
  exit 3
fi
sdk="$VENV/nbvh-sdk/nbvh"
mkdir -p "$sdk"
ln -sfn "$PWD/client" "$sdk/client"
ln -sfn "$PWD/proto" "$sdk/proto"
echo "$WANT" >"$STAMP"
echo "blender env: $VENV ready in $((SECONDS - start)) s ($WANT)" >&2
