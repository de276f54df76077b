#!/usr/bin/env bash
# Check the formatting of the C++ sources against .clang-format: check_cpp_format.sh [--fix] [FILE...]
#
# Without FILE: every tracked *.cpp, *.hpp, *.h and *.inc file. Exits 1 (listing the offending lines) when one differs
# from its formatted self; --fix rewrites the files in place instead.
#
# The formatting depends on the clang-format release, so the release is pinned: a clang-format on PATH (or
# $CLANG_FORMAT) is used only when it is that release; otherwise the PyPI wheel of that release is installed once
# into build/tools/clang-format-VERSION (never into .venv) and used from there.
set -euo pipefail
cd "$(dirname "$0")/.."
CLANG_FORMAT_VERSION=19.1.7
TOOLS=build/tools/clang-format-$CLANG_FORMAT_VERSION

fix=0
if [ "${1:-}" = "--fix" ]; then
  fix=1
  shift
fi

is_pinned() {  # is_pinned EXE: true when EXE is clang-format $CLANG_FORMAT_VERSION
  "$1" --version 2>/dev/null | grep -q "clang-format version $CLANG_FORMAT_VERSION\b"
}

find_clang_format() {
  local candidate
  for candidate in "${CLANG_FORMAT:-}" clang-format "clang-format-${CLANG_FORMAT_VERSION%%.*}"; do
    if [ -n "$candidate" ] && command -v "$candidate" >/dev/null 2>&1 && is_pinned "$(command -v "$candidate")"; then
      command -v "$candidate"
      return
    fi
  done
  local wheel=$TOOLS/clang_format/data/bin/clang-format
  if [ ! -x "$wheel" ]; then
    local python
    # The project's virtual environment first: a bare machine's python3 may lack pip or refuse installs (PEP 668).
    python=$( [ -x .venv/bin/python ] && echo .venv/bin/python || command -v python3 || command -v python || true)
    if [ -z "$python" ]; then
      echo "check_cpp_format.sh: needs clang-format $CLANG_FORMAT_VERSION, or python3 to install it from PyPI" >&2
      exit 2
    fi
    echo "installing clang-format $CLANG_FORMAT_VERSION into $TOOLS" >&2
    rm -rf "$TOOLS"
    "$python" -m pip install --quiet --disable-pip-version-check --no-deps --target "$TOOLS" \
      "clang-format==$CLANG_FORMAT_VERSION" >&2
  fi
  if ! is_pinned "$wheel"; then
    echo "check_cpp_format.sh: $wheel is not clang-format $CLANG_FORMAT_VERSION" >&2
    exit 2
  fi
  echo "$PWD/$wheel"
}

CLANG_FORMAT_EXE=$(find_clang_format)
if [ $# -gt 0 ]; then
  files=("$@")
else
  mapfile -t files < <(git ls-files -- '*.cpp' '*.hpp' '*.h' '*.inc')
fi
if [ ${#files[@]} -eq 0 ]; then
  echo "no C++ files"
  exit 0
fi
if [ $fix = 1 ]; then
  "$CLANG_FORMAT_EXE" -i --style=file "${files[@]}"
  echo "formatted ${#files[@]} files with clang-format $CLANG_FORMAT_VERSION"
elif "$CLANG_FORMAT_EXE" --dry-run --Werror --style=file "${files[@]}"; then
  echo "${#files[@]} C++ files formatted as .clang-format says (clang-format $CLANG_FORMAT_VERSION)"
else
  echo "C++ formatting differs from .clang-format: scripts/check_cpp_format.sh --fix [FILE...] rewrites the files" >&2
  exit 1
fi
