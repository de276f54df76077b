#!/usr/bin/env bash
# Check the API's protos (proto/nbvh/v1) with buf, as buf.yaml configures it:
#
#   check_proto.sh                    buf lint, then buf breaking against the last released API
#   check_proto.sh --update-baseline  rewrite the baseline from the working tree (at a release, see below)
#   check_proto.sh --print-buf        install buf when missing and print its path (for tests/proto/test_buf.py)
#
# Exits 1 on a lint finding or a breaking change, listing them. buf is pinned: a buf on PATH (or $BUF) is used only
# when it is that release; otherwise it is built from its Go module into build/tools/buf-VERSION once (a few
# minutes on a clean machine: the module downloads and the compile; later runs take a second).
#
# The baseline, proto/api-baseline.binpb, is the last released API as a buf image (its files with their imports,
# no source info). `buf breaking` compares the working tree with it under the FILE rules: wire, JSON and
# generated-code compatibility. At a release, once the release commit's protos are final, run
# `scripts/check_proto.sh --update-baseline` and commit the image with the release, naming the release in the
# commit message; from then on that API is the one clients have and every change must keep it working. The first
# baseline is the API as of commit b193b7b (no release had been tagged yet). A deliberately incompatible API is a
# new package (nbvh.v2) beside the old one, not an edit of nbvh.v1.
set -euo pipefail
cd "$(dirname "$0")/.."
BUF_VERSION=1.75.0
TOOLS=build/tools/buf-$BUF_VERSION
BASELINE=proto/api-baseline.binpb

is_pinned() {  # is_pinned EXE: true when EXE is buf $BUF_VERSION
  [ "$("$1" --version 2>/dev/null)" = "$BUF_VERSION" ]
}

find_buf() {
  local candidate
  for candidate in "${BUF:-}" buf; do
    if [ -n "$candidate" ] && command -v "$candidate" >/dev/null 2>&1 && is_pinned "$(command -v "$candidate")"; then
      command -v "$candidate"
      return
    fi
  done
  local exe=$TOOLS/bin/buf
  if [ ! -x "$exe" ]; then
    local go
    go=$(command -v go || { [ -x /usr/local/go/bin/go ] && echo /usr/local/go/bin/go; } || true)
    if [ -z "$go" ]; then
      echo "check_proto.sh: needs buf $BUF_VERSION, or a Go toolchain to build it from its module" >&2
      exit 2
    fi
    echo "building buf $BUF_VERSION from its Go module into $TOOLS (a few minutes, once)" >&2
    local started=$SECONDS
    rm -rf "$TOOLS"
    mkdir -p "$TOOLS/bin"
    GOBIN="$PWD/$TOOLS/bin" "$go" install -trimpath -ldflags="-s -w" \
      "github.com/bufbuild/buf/cmd/buf@v$BUF_VERSION" >&2
    echo "built buf $BUF_VERSION in $((SECONDS - started)) s" >&2
  fi
  if ! is_pinned "$exe"; then
    echo "check_proto.sh: $exe is not buf $BUF_VERSION" >&2
    exit 2
  fi
  echo "$PWD/$exe"
}

BUF_EXE=$(find_buf)
case "${1:-}" in
  --print-buf)
    echo "$BUF_EXE"
    exit 0
    ;;
  --update-baseline)
    "$BUF_EXE" build --exclude-source-info -o "$BASELINE"
    echo "wrote $BASELINE from the working tree's protos; commit it with the release"
    exit 0
    ;;
  "") ;;
  *)
    echo "usage: check_proto.sh [--update-baseline | --print-buf]" >&2
    exit 2
    ;;
esac

# buf names the files by its module root (proto-root/nbvh/proto/...); say where they are (proto/...).
in_tree() { sed 's#^proto-root/nbvh/proto/#proto/#'; }
files=$("$BUF_EXE" ls-files | wc -l)
if ! "$BUF_EXE" lint 2>&1 | in_tree; then
  echo "buf lint findings (buf.yaml has the rules and the documented exceptions)" >&2
  exit 1
fi
if ! "$BUF_EXE" breaking --against "$BASELINE" 2>&1 | in_tree; then
  echo "breaking changes against the last released API ($BASELINE): keep the released names, numbers and" \
    "types; see scripts/check_proto.sh" >&2
  exit 1
fi
echo "$files proto files pass buf lint and buf breaking against $BASELINE (buf $BUF_VERSION)"
