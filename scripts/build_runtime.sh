#!/usr/bin/env bash
# Configure and build the C++ runtime SDK (client/runtime): build_runtime.sh BUILD_DIR [BUILD_TYPE] [cmake args...]
set -euo pipefail
cd "$(dirname "$0")/.."
build=${1:-build/runtime}
type=${2:-Release}
shift $(( $# > 2 ? 2 : $# ))
missing=()
command -v cmake >/dev/null 2>&1 || missing+=(cmake)
command -v c++ >/dev/null 2>&1 || missing+=(g++)
[ -f /usr/include/gtest/gtest.h ] || missing+=(libgtest-dev)
[ -f /usr/include/nlohmann/json.hpp ] || missing+=(nlohmann-json3-dev)
[ -f /usr/include/embree3/rtcore.h ] || missing+=(libembree-dev)
[ -f /usr/include/tiny_obj_loader.h ] || missing+=(libtinyobjloader-dev)
[ -f /usr/include/stb/stb_image_write.h ] || missing+=(libstb-dev)
[ -f /usr/include/tiny_gltf.h ] || missing+=(libtinygltf-dev)
[ -f /usr/include/OpenEXR/ImfOutputFile.h ] || missing+=(libopenexr-dev)
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    apt-get update -qq && apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "the C++ runtime needs: ${missing[*]}" >&2
    exit 1
  fi
fi
cmake -S client/runtime -B "$build" -DCMAKE_BUILD_TYPE="$type" "$@" >/dev/null
cmake --build "$build" -j "$(nproc)"
