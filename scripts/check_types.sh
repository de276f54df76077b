#!/usr/bin/env bash
# Type-check the nbvh namespace with mypy, for the Python version pyproject.toml promises ([tool.mypy]).
# mypy cannot follow the install's nbvh.* -> layer-folder mapping, so it checks build/typecheck/nbvh/, a tree of
# links to the layer folders that spells the mapping out.
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p build/typecheck/nbvh
for layer in proto client worker server; do
  ln -sfn "../../../$layer" "build/typecheck/nbvh/$layer"
done
exec .venv/bin/mypy -p nbvh "$@"
