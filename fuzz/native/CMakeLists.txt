# libFuzzer targets for the C++ runtime SDK (client/runtime): build with clang, e.g. through scripts/fuzz.sh.
# The runtime is compiled here again with coverage instrumentation (-fsanitize=fuzzer-no-link) and ASan + UBSan, so
# the fuzzer sees its branches and every memory error is a crash.
cmake_minimum_required(VERSION 3.16)
project(nbvh_fuzz LANGUAGES C CXX)

if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  message(FATAL_ERROR "the fuzz targets need clang (libFuzzer): configure with -DCMAKE_CXX_COMPILER=clang++")
endif()

set(NBVH_FUZZ_FLAGS -fsanitize=address,undefined -fno-sanitize-recover=undefined -fno-omit-frame-pointer -g)
add_compile_options(-fsanitize=fuzzer-no-link ${NBVH_FUZZ_FLAGS})
add_link_options(${NBVH_FUZZ_FLAGS})

set(NBVH_BUILD_TESTS OFF CACHE BOOL "" FORCE)
set(NBVH_WITH_EMBREE OFF CACHE BOOL "" FORCE)
add_subdirectory(${CMAKE_CURRENT_SOURCE_DIR}/../../client/runtime runtime EXCLUDE_FROM_ALL)

foreach(target bundle_reader bundle_query scene_manifest)
  add_executable(fuzz_${target} fuzz_${target}.cpp)
  target_compile_features(fuzz_${target} PRIVATE cxx_std_17)
  target_link_libraries(fuzz_${target} PRIVATE nbvh::runtime_static)
  target_link_options(fuzz_${target} PRIVATE -fsanitize=fuzzer)
endforeach()
# The manifest reader is internal to the runtime (src/scene_manifest.hpp): its target reads it from there.
target_include_directories(fuzz_scene_manifest PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/../../client/runtime/src)
