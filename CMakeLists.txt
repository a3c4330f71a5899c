cmake_minimum_required(VERSION 3.22)
project(stwam_serve VERSION 0.1.0 LANGUAGES CXX)

# Parts of the product. `model/` needs only LibTorch; the server and clients add gRPC and friends.
option(STWAM_BUILD_MODEL "Build the LibTorch model library and its tools" ON)
option(STWAM_BUILD_SERVER "Build the gRPC policy server" ON)
option(STWAM_BUILD_CLIENTS "Build the client library and clients" ON)
option(STWAM_BUILD_TESTS "Build the GoogleTest suites" ON)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

find_program(CCACHE_PROGRAM ccache)
if(CCACHE_PROGRAM)
  # PCH-friendly ccache: the precompiled LibTorch header is keyed by content, not by timestamps.
  set(CMAKE_CXX_COMPILER_LAUNCHER ${CMAKE_COMMAND} -E env
      "CCACHE_SLOPPINESS=pch_defines,time_macros,include_file_mtime,include_file_ctime" ${CCACHE_PROGRAM})
endif()

include(cmake/warnings.cmake)
include(cmake/sanitizers.cmake)

list(APPEND CMAKE_PREFIX_PATH /usr/lib/x86_64-linux-gnu/cmake)
find_package(Torch REQUIRED)
find_package(nlohmann_json REQUIRED)
find_package(PkgConfig REQUIRED)
# libsentencepiece bundles its own protobuf-lite and exports it; loaded next to libtorch (which
# links libprotobuf) it interposes protobuf symbols and crashes at start-up. The model therefore
# has a native sentencepiece reader; the library is only used by a torch-free reference tool.
pkg_check_modules(SENTENCEPIECE IMPORTED_TARGET sentencepiece)
# Abseil: every binary's flags (common/flags.h); the server and clients use its status types too.
find_package(absl CONFIG REQUIRED)

if(STWAM_BUILD_SERVER OR STWAM_BUILD_CLIENTS)
  # Debian's gRPC config lacks the codegen helpers; proto/ calls protoc + grpc_cpp_plugin itself.
  find_package(Protobuf REQUIRED)
  find_package(gRPC CONFIG REQUIRED)
endif()
if(STWAM_BUILD_SERVER)
  find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs)
  find_package(prometheus-cpp CONFIG REQUIRED)
  find_package(spdlog CONFIG REQUIRED)
  # /metrics (server/metrics_http.h): prometheus-cpp's civetweb exposer cannot start with OpenBLAS loaded.
  pkg_check_modules(HTTPLIB REQUIRED IMPORTED_TARGET cpp-httplib)
endif()

if(STWAM_BUILD_TESTS)
  enable_testing()
  find_package(GTest REQUIRED)
endif()

# ---- Fuzzing -------------------------------------------------------------------------------------
# -DSTWAM_BUILD_FUZZERS=ON (clang only; scripts/ci-fuzz.sh) adds the libFuzzer targets of tests/fuzz and
# compiles EVERY target of the build with coverage instrumentation, ASan and UBSan (UB aborts), so the
# product code the fuzzers reach is checked as well. Use a build folder of its own (build/fuzz).
option(STWAM_BUILD_FUZZERS "Build the libFuzzer targets of tests/fuzz (needs clang; instruments every target)" OFF)
if(STWAM_BUILD_FUZZERS)
  if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
    message(FATAL_ERROR "STWAM_BUILD_FUZZERS needs clang (e.g. CXX=clang++-14), not ${CMAKE_CXX_COMPILER_ID}")
  endif()
  # Line tables are enough for file:line in reports and much cheaper to compile than full debug info.
  add_compile_options(-fsanitize=fuzzer-no-link,address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer
                      -gline-tables-only)
  add_link_options(-fsanitize=address,undefined)
  enable_testing()
  add_subdirectory(tests/fuzz)
endif()
# ---- end of fuzzing -----------------------------------------------------------------------------------------

add_subdirectory(common)
# model/ also holds the torch-free stwam_config that the server core links.
if(STWAM_BUILD_MODEL OR STWAM_BUILD_SERVER)
  add_subdirectory(model)
endif()
if(STWAM_BUILD_SERVER OR STWAM_BUILD_CLIENTS)
  add_subdirectory(proto)
endif()
if(STWAM_BUILD_SERVER)
  add_subdirectory(server)
endif()
# Clients: the stwam_client library and the stwam-sim MuJoCo client; never LibTorch. The
# server build needs the library as well (stwam-loadgen).
if(STWAM_BUILD_SERVER OR STWAM_BUILD_CLIENTS)
  add_subdirectory(client)
endif()
if(STWAM_BUILD_TESTS)
  add_subdirectory(tests)
endif()
