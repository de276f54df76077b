#!/usr/bin/env bash
# The fast inner loop, in under two minutes: lint, formatting (Python and C++), the protos (buf lint and breaking),
# types, and the tests that need no services and no training (pytest -m "not slow", with PostgreSQL, Redis and MinIO
# switched off). The test command (scripts/test.sh) runs it first; extra arguments go to pytest (e.g. -x, -k store).
# A clean machine's first run also builds buf (scripts/check_proto.sh, a few minutes, once).
#
#   scripts/check.sh            everything
#   scripts/check.sh --fix      rewrite what ruff and clang-format can fix, then check
set -euo pipefail
cd "$(dirname "$0")/.."
phase() { echo "== check.sh: $* (at ${SECONDS}s)" >&2; }
[ -x .venv/bin/ruff ] || scripts/bootstrap.sh

fix=0
if [ "${1:-}" = "--fix" ]; then
  fix=1
  shift
fi

phase "ruff"
if [ $fix = 1 ]; then
  .venv/bin/ruff check --fix --quiet .
  .venv/bin/ruff format --quiet .
  scripts/check_cpp_format.sh --fix
fi
.venv/bin/ruff check --quiet .
.venv/bin/ruff format --check --quiet .

phase "clang-format"
scripts/check_cpp_format.sh

phase "buf (proto lint, breaking changes against the released API)"
scripts/check_proto.sh

phase "mypy"
scripts/check_types.sh

phase "fast tests"
NBVH_TEST_SERVICES=off .venv/bin/python -m pytest -q -m "not slow" -p no:cacheprovider "$@"
