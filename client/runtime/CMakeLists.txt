# nbvh native runtime: reads .nbvh bundles (docs/bundle-format.md) and answers ray queries on the CPU.
# Standard library + threads, and the header-only nlohmann/json (Debian: nlohmann-json3-dev) for scene manifests,
# compiled in privately (nothing of it is in the installed interface).
cmake_minimum_required(VERSION 3.16)
project(nbvh_runtime VERSION 0.1.0 LANGUAGES C CXX)

option(NBVH_SANITIZE "Build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)
option(NBVH_BUILD_TESTS "Build the GoogleTest suite and the parity tool" ON)

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)

find_package(Threads REQUIRED)
include(GNUInstallDirs)
include(CMakePackageConfigHelpers)

# Native code shared with the Python extension modules (client/native/common: the one parallel_for of docs/runtime.md,
# "Threading"). Header-only and private: compiled into the libraries and tools, never installed.
set(NBVH_NATIVE_COMMON_DIR ${CMAKE_CURRENT_SOURCE_DIR}/../native)
if(NOT EXISTS ${NBVH_NATIVE_COMMON_DIR}/common/parallel_for.hpp)
  message(FATAL_ERROR "client/runtime needs the repository's client/native/common (not found at ${NBVH_NATIVE_COMMON_DIR})")
endif()

set(NBVH_WARNINGS -Wall -Wextra)
set(NBVH_OPT $<$<OR:$<CONFIG:Release>,$<CONFIG:RelWithDebInfo>>:-O3>)
set(NBVH_SAN_FLAGS -fsanitize=address,undefined -fno-omit-frame-pointer)

function(nbvh_apply_flags target)
  target_compile_options(${target} PRIVATE ${NBVH_WARNINGS} ${NBVH_OPT} -ffp-contract=off)
  if(NBVH_SANITIZE)
    target_compile_options(${target} PRIVATE ${NBVH_SAN_FLAGS})
    target_link_options(${target} PRIVATE ${NBVH_SAN_FLAGS})
  endif()
endfunction()

set(NBVH_SOURCES
  src/crc32.cpp
  src/half.cpp
  src/mapped_file.cpp
  src/bundle.cpp
  src/evaluator.cpp
  src/runtime.cpp
  src/scene_manifest.cpp
  src/scene.cpp
  src/c_api.cpp
)
find_package(nlohmann_json 3 REQUIRED)

# Compiled once (position independent), linked into both libraries.
add_library(nbvh_runtime_objects OBJECT ${NBVH_SOURCES})
target_include_directories(nbvh_runtime_objects
  PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include>
  PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src ${NBVH_NATIVE_COMMON_DIR}
  $<TARGET_PROPERTY:nlohmann_json::nlohmann_json,INTERFACE_INCLUDE_DIRECTORIES>)
target_compile_definitions(nbvh_runtime_objects PRIVATE NBVH_BUILDING_LIBRARY)
set_target_properties(nbvh_runtime_objects PROPERTIES CXX_VISIBILITY_PRESET hidden VISIBILITY_INLINES_HIDDEN ON)
target_link_libraries(nbvh_runtime_objects PUBLIC Threads::Threads)
nbvh_apply_flags(nbvh_runtime_objects)
# The kernels pass 256-bit vectors between static functions of one file; no ABI is crossed.
set_source_files_properties(src/evaluator.cpp PROPERTIES COMPILE_OPTIONS -Wno-psabi)

add_library(nbvh_runtime STATIC $<TARGET_OBJECTS:nbvh_runtime_objects>)
add_library(nbvh_runtime_shared SHARED $<TARGET_OBJECTS:nbvh_runtime_objects>)
set_target_properties(nbvh_runtime_shared PROPERTIES
  OUTPUT_NAME nbvh_runtime
  VERSION ${PROJECT_VERSION}
  SOVERSION ${PROJECT_VERSION_MAJOR}.${PROJECT_VERSION_MINOR})
foreach(lib nbvh_runtime nbvh_runtime_shared)
  target_include_directories(${lib} PUBLIC
    $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include>
    $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>)
  target_link_libraries(${lib} PUBLIC Threads::Threads)
  target_compile_features(${lib} PUBLIC cxx_std_17)
  if(NBVH_SANITIZE)
    target_link_options(${lib} INTERFACE ${NBVH_SAN_FLAGS})
  endif()
endforeach()
add_library(nbvh::runtime ALIAS nbvh_runtime_shared)
add_library(nbvh::runtime_static ALIAS nbvh_runtime)

# ---- install: headers, both libraries, CMake package (nbvh::runtime, nbvh::runtime_static), pkg-config -----
install(DIRECTORY include/nbvh DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
set_target_properties(nbvh_runtime_shared PROPERTIES EXPORT_NAME runtime)
set_target_properties(nbvh_runtime PROPERTIES EXPORT_NAME runtime_static)
install(TARGETS nbvh_runtime nbvh_runtime_shared EXPORT nbvh_runtimeTargets
  ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR}
  LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR}
  RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR}
  INCLUDES DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
set(NBVH_CMAKE_DIR ${CMAKE_INSTALL_LIBDIR}/cmake/nbvh_runtime)
install(EXPORT nbvh_runtimeTargets NAMESPACE nbvh:: DESTINATION ${NBVH_CMAKE_DIR})
configure_package_config_file(cmake/nbvh_runtimeConfig.cmake.in
  ${CMAKE_CURRENT_BINARY_DIR}/nbvh_runtimeConfig.cmake INSTALL_DESTINATION ${NBVH_CMAKE_DIR})
write_basic_package_version_file(${CMAKE_CURRENT_BINARY_DIR}/nbvh_runtimeConfigVersion.cmake
  VERSION ${PROJECT_VERSION} COMPATIBILITY SameMinorVersion)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/nbvh_runtimeConfig.cmake
  ${CMAKE_CURRENT_BINARY_DIR}/nbvh_runtimeConfigVersion.cmake DESTINATION ${NBVH_CMAKE_DIR})
# The .pc file is relocatable (prefix relative to its own folder), so `cmake --install --prefix X` works too.
if(IS_ABSOLUTE "${CMAKE_INSTALL_LIBDIR}")
  set(NBVH_PC_PREFIX "${CMAKE_INSTALL_PREFIX}")
  set(NBVH_PC_LIBDIR "${CMAKE_INSTALL_LIBDIR}")
else()
  file(RELATIVE_PATH NBVH_PC_UP "/prefix/${CMAKE_INSTALL_LIBDIR}/pkgconfig" "/prefix")
  string(REGEX REPLACE "/$" "" NBVH_PC_UP "${NBVH_PC_UP}")
  set(NBVH_PC_PREFIX "\${pcfiledir}/${NBVH_PC_UP}")
  set(NBVH_PC_LIBDIR "\${prefix}/${CMAKE_INSTALL_LIBDIR}")
endif()
if(IS_ABSOLUTE "${CMAKE_INSTALL_INCLUDEDIR}")
  set(NBVH_PC_INCLUDEDIR "${CMAKE_INSTALL_INCLUDEDIR}")
else()
  set(NBVH_PC_INCLUDEDIR "\${prefix}/${CMAKE_INSTALL_INCLUDEDIR}")
endif()
configure_file(cmake/nbvh_runtime.pc.in ${CMAKE_CURRENT_BINARY_DIR}/nbvh_runtime.pc @ONLY)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/nbvh_runtime.pc DESTINATION ${CMAKE_INSTALL_LIBDIR}/pkgconfig)

# ---- tests ---------------------------------------------------------------------------------------------------
if(NBVH_BUILD_TESTS)
  enable_testing()
  find_package(GTest QUIET)
  if(NOT GTest_FOUND AND EXISTS /usr/src/googletest/CMakeLists.txt)
    set(INSTALL_GTEST OFF CACHE BOOL "" FORCE)
    set(BUILD_GMOCK OFF CACHE BOOL "" FORCE)
    add_subdirectory(/usr/src/googletest ${CMAKE_CURRENT_BINARY_DIR}/googletest EXCLUDE_FROM_ALL)
    add_library(GTest::gtest_main ALIAS gtest_main)
  endif()

  # The parity tool: compares this runtime with vectors written by the Python reference
  # (tests/client/runtime/test_parity_vectors.py). Usage: nbvh_runtime_parity <folder>.
  # Test tooling reads the vector index with nlohmann/json (found above for the scene manifest reader).
  add_executable(nbvh_runtime_parity tests/parity_main.cpp)
  target_include_directories(nbvh_runtime_parity PRIVATE tests)
  target_link_libraries(nbvh_runtime_parity PRIVATE nbvh_runtime nlohmann_json::nlohmann_json)
  nbvh_apply_flags(nbvh_runtime_parity)

  if(TARGET GTest::gtest_main)
    include(GoogleTest)
    add_executable(nbvh_runtime_tests
      tests/test_crc_half.cpp
      tests/test_reader.cpp
      tests/test_evaluator.cpp
      tests/test_traversal.cpp
      tests/test_c_api.cpp
      tests/test_bundle_builder.cpp
      tests/test_parallel_for.cpp
      tests/test_scene.cpp)
    target_include_directories(nbvh_runtime_tests PRIVATE src tests ${NBVH_NATIVE_COMMON_DIR})
    target_link_libraries(nbvh_runtime_tests PRIVATE nbvh_runtime GTest::gtest_main nlohmann_json::nlohmann_json)
    nbvh_apply_flags(nbvh_runtime_tests)
    gtest_discover_tests(nbvh_runtime_tests DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300)
  else()
    message(WARNING "GoogleTest not found: the unit tests are not built (apt-get install libgtest-dev)")
  endif()
endif()

# ---- Embree 3 adapter (nbvh_embree), its tests and the nbvh-trace example (docs/runtime.md) --------------------
find_package(embree 3 QUIET)
if(embree_FOUND)
  set(NBVH_EMBREE_DEFAULT ON)
else()
  set(NBVH_EMBREE_DEFAULT OFF)
  message(STATUS "Embree 3 not found: the Embree adapter is not built (apt-get install libembree-dev)")
endif()
option(NBVH_WITH_EMBREE "Build the Embree 3 adapter, its tests and nbvh-trace" ${NBVH_EMBREE_DEFAULT})
if(NBVH_WITH_EMBREE)
  if(NOT embree_FOUND)
    find_package(embree 3 REQUIRED)
  endif()
  add_library(nbvh_embree STATIC embree/src/embree_adapter.cpp)
  target_include_directories(nbvh_embree PUBLIC
    $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/embree/include>
    $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>)
  target_include_directories(nbvh_embree PRIVATE ${NBVH_NATIVE_COMMON_DIR})
  target_link_libraries(nbvh_embree PUBLIC nbvh_runtime embree)
  nbvh_apply_flags(nbvh_embree)
  add_library(nbvh::embree ALIAS nbvh_embree)
  # Installed as the package's `embree` component: its own export set, loaded by the package config only when
  # that file exists, so a package built without Embree stays usable (and says so when the component is asked for).
  set_target_properties(nbvh_embree PROPERTIES EXPORT_NAME embree)
  install(FILES embree/include/nbvh/embree_adapter.hpp DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/nbvh)
  install(TARGETS nbvh_embree EXPORT nbvh_runtimeEmbreeTargets ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR})
  install(EXPORT nbvh_runtimeEmbreeTargets NAMESPACE nbvh:: DESTINATION ${NBVH_CMAKE_DIR})

  if(NBVH_BUILD_TESTS AND TARGET GTest::gtest_main)
    add_executable(nbvh_embree_tests tests/test_embree_adapter.cpp)
    target_link_libraries(nbvh_embree_tests PRIVATE nbvh_embree GTest::gtest_main)
    target_compile_definitions(nbvh_embree_tests PRIVATE
      NBVH_SAMPLE_BUNDLE="${CMAKE_CURRENT_SOURCE_DIR}/../../bench/results/sample_scene.nbvh")
    nbvh_apply_flags(nbvh_embree_tests)
    gtest_discover_tests(nbvh_embree_tests DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300)
  endif()

  find_package(nlohmann_json 3 QUIET)
  find_package(tinyobjloader QUIET)
  find_package(OpenEXR 3 CONFIG QUIET)
  find_path(NBVH_STB_INCLUDE_DIR stb/stb_image_write.h)
  find_path(NBVH_TINYGLTF_INCLUDE_DIR tiny_gltf.h)  # Debian's libtinygltf-dev: a scene package's kept GLB meshes
  if(nlohmann_json_FOUND AND tinyobjloader_FOUND AND OpenEXR_FOUND AND NBVH_STB_INCLUDE_DIR AND NBVH_TINYGLTF_INCLUDE_DIR)
    add_executable(nbvh-trace examples/nbvh_trace/main.cpp)
    target_include_directories(nbvh-trace PRIVATE ${NBVH_STB_INCLUDE_DIR} ${NBVH_TINYGLTF_INCLUDE_DIR}
      ${NBVH_NATIVE_COMMON_DIR})
    target_link_libraries(nbvh-trace PRIVATE nbvh_embree nlohmann_json::nlohmann_json tinyobjloader::tinyobjloader
      OpenEXR::OpenEXR)
    nbvh_apply_flags(nbvh-trace)
    if(NBVH_BUILD_TESTS AND TARGET GTest::gtest_main)
      # Renders through the nbvh-trace executable and reads its EXR and PNG back.
      add_executable(nbvh_trace_tests tests/test_nbvh_trace.cpp)
      target_include_directories(nbvh_trace_tests PRIVATE ${NBVH_STB_INCLUDE_DIR})
      target_link_libraries(nbvh_trace_tests PRIVATE nbvh_runtime OpenEXR::OpenEXR GTest::gtest_main)
      target_compile_definitions(nbvh_trace_tests PRIVATE
        NBVH_TRACE_EXE="$<TARGET_FILE:nbvh-trace>"
        NBVH_GROUND_OBJ="${CMAKE_CURRENT_SOURCE_DIR}/examples/nbvh_trace/scenes/ground.obj"
        NBVH_SAMPLE_BUNDLE="${CMAKE_CURRENT_SOURCE_DIR}/../../bench/results/sample_scene.nbvh")
      nbvh_apply_flags(nbvh_trace_tests)
      add_dependencies(nbvh_trace_tests nbvh-trace)
      gtest_discover_tests(nbvh_trace_tests DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300)
    endif()
  else()
    message(STATUS "nbvh-trace not built: needs nlohmann-json3-dev, libtinyobjloader-dev, libopenexr-dev, libstb-dev and libtinygltf-dev")
  endif()
endif()

# ---- the timing tool of bench/runtime.py (not installed) ------------------------------------------------------
if(NBVH_BUILD_TESTS)
  add_executable(nbvh_runtime_bench tools/bench_main.cpp)
  target_include_directories(nbvh_runtime_bench PRIVATE ${NBVH_NATIVE_COMMON_DIR})
  if(NBVH_WITH_EMBREE)
    target_link_libraries(nbvh_runtime_bench PRIVATE nbvh_embree ${CMAKE_DL_LIBS})
    target_compile_definitions(nbvh_runtime_bench PRIVATE NBVH_BENCH_EMBREE)
  else()
    target_link_libraries(nbvh_runtime_bench PRIVATE nbvh_runtime ${CMAKE_DL_LIBS})
  endif()
  nbvh_apply_flags(nbvh_runtime_bench)
endif()
