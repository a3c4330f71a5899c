# libFuzzer targets, configured with -DSTWAM_BUILD_FUZZERS=ON and clang (scripts/ci-fuzz.sh).
# The root CMakeLists compiles every target of such a build with -fsanitize=fuzzer-no-link,address,undefined,
# so the product code the fuzzers reach is coverage-instrumented and sanitized; here each <name>_fuzz links
# libFuzzer's main. Each fuzzer is a ctest test (label `fuzz`) that runs it for STWAM_FUZZ_CI_SECONDS over
# its checked-in seeds and regressions and fails on any finding (see README.md).
set(STWAM_FUZZ_CI_SECONDS 20 CACHE STRING "Seconds each fuzzer runs under ctest -L fuzz")
set(STWAM_FUZZ_SRC ${CMAKE_CURRENT_SOURCE_DIR})

# stwam_add_fuzzer(<name> MAX_LEN <bytes> [SOURCES <src>...] [LIBS <lib>...] [SEEDS <corpus dir name>]
#                  [FLAGS <libFuzzer flag>...])
# Builds <name>_fuzz from <name>_fuzz.cc plus SOURCES and registers test fuzz.<name>, which reads
# corpus/<SEEDS or name>/ and regressions/<name>/ and, when present, dicts/<name>.dict. MAX_LEN bounds
# the inputs libFuzzer makes (a little above the largest seed: longer inputs only slow it down).
function(stwam_add_fuzzer name)
  cmake_parse_arguments(F "" "SEEDS;MAX_LEN" "SOURCES;LIBS;FLAGS" ${ARGN})
  if(NOT F_SEEDS)
    set(F_SEEDS ${name})
  endif()
  add_executable(${name}_fuzz ${STWAM_FUZZ_SRC}/${name}_fuzz.cc ${F_SOURCES})
  target_include_directories(${name}_fuzz PRIVATE ${PROJECT_SOURCE_DIR} ${PROJECT_SOURCE_DIR}/tests)
  target_link_libraries(${name}_fuzz PRIVATE ${F_LIBS})
  target_link_options(${name}_fuzz PRIVATE -fsanitize=fuzzer)
  stwam_set_warnings(${name}_fuzz)
  set(flags -max_len=${F_MAX_LEN} ${F_FLAGS})
  if(EXISTS ${STWAM_FUZZ_SRC}/dicts/${name}.dict)
    list(APPEND flags -dict=${STWAM_FUZZ_SRC}/dicts/${name}.dict)
  endif()
  add_test(NAME fuzz.${name}
           COMMAND bash ${STWAM_FUZZ_SRC}/run_fuzzer.sh $<TARGET_FILE:${name}_fuzz> ${STWAM_FUZZ_CI_SECONDS}
                   ${CMAKE_BINARY_DIR}/fuzz-artifacts/${name} ${STWAM_FUZZ_SRC}/corpus/${F_SEEDS}
                   ${STWAM_FUZZ_SRC}/regressions/${name} -- ${flags})
  math(EXPR timeout "${STWAM_FUZZ_CI_SECONDS} * 3 + 60")
  set_tests_properties(fuzz.${name} PROPERTIES LABELS "fuzz" TIMEOUT ${timeout})
  # The same facts for scripts/fuzz.sh (sourced by bash).
  list(JOIN flags " " flags_text)
  set(env "FUZZER='$<TARGET_FILE:${name}_fuzz>'\n")
  string(APPEND env "SEEDS='${STWAM_FUZZ_SRC}/corpus/${F_SEEDS}'\n")
  string(APPEND env "REGRESSIONS='${STWAM_FUZZ_SRC}/regressions/${name}'\n")
  string(APPEND env "FLAGS='${flags_text}'\n")
  file(GENERATE OUTPUT ${CMAKE_BINARY_DIR}/fuzz-targets/${name}.env CONTENT "${env}")
endfunction()

# ---- LibTorch readers: only the io/ translation units they need, not the whole stwam_model. ----
set(STWAM_FUZZ_MODEL_IO_SOURCES safetensors.cc checkpoint.cc checkpoint_internal.cc pickle_value.cc unpickler.cc
    pickler.cc zip_guard.cc)
list(TRANSFORM STWAM_FUZZ_MODEL_IO_SOURCES PREPEND ${PROJECT_SOURCE_DIR}/model/io/)
add_library(stwam_fuzz_model_io STATIC ${STWAM_FUZZ_MODEL_IO_SOURCES})
target_include_directories(stwam_fuzz_model_io PUBLIC ${PROJECT_SOURCE_DIR})
target_include_directories(stwam_fuzz_model_io SYSTEM PUBLIC ${TORCH_INCLUDE_DIRS})
target_link_libraries(stwam_fuzz_model_io PUBLIC ${TORCH_LIBRARIES} nlohmann_json::nlohmann_json)
target_compile_options(stwam_fuzz_model_io PUBLIC ${TORCH_CXX_FLAGS})
stwam_set_warnings(stwam_fuzz_model_io)
stwam_torch_pch(stwam_fuzz_model_io)  # The LibTorch headers are most of the fuzz build's compile time.

stwam_add_fuzzer(safetensors MAX_LEN 4096 LIBS stwam_fuzz_model_io)
target_precompile_headers(safetensors_fuzz REUSE_FROM stwam_fuzz_model_io)
# -detect_leaks=0: LibTorch 1.13's PyTorchStreamReader leaks its zip state whenever its constructor throws
# (see lsan.supp); checking every such input for leaks would cost a heap scan each. Leaks still fail the
# run at exit (lsan.supp hides only allocations made inside libtorch_cpu).
stwam_add_fuzzer(checkpoint MAX_LEN 8192 LIBS stwam_fuzz_model_io FLAGS -detect_leaks=0)
target_precompile_headers(checkpoint_fuzz REUSE_FROM stwam_fuzz_model_io)

# ---- Server: observation decoding, and the whole PolicyServiceImpl over the FakeBackend. ----
if(STWAM_BUILD_SERVER)
  stwam_add_fuzzer(observation MAX_LEN 16384 LIBS stwam_server_core stwam_config opencv_core opencv_imgcodecs)
  stwam_add_fuzzer(policy_service MAX_LEN 16384 SEEDS observation LIBS stwam_server_core stwam_config
                   spdlog::spdlog)
endif()

# ---- The Piper CAN codec: one torch- and gRPC-free source file. ----
if(TARGET absl::statusor)
  stwam_add_fuzzer(piper_protocol MAX_LEN 256 SOURCES ${PROJECT_SOURCE_DIR}/client/piper/piper_protocol.cc
                   LIBS absl::status absl::statusor absl::strings absl::str_format)
endif()

# Writes the seed corpora (run once by hand, see README.md); not part of the CI run.
if(STWAM_BUILD_SERVER)
  add_executable(stwam_fuzz_make_seeds EXCLUDE_FROM_ALL ${STWAM_FUZZ_SRC}/make_seeds.cc
                 ${PROJECT_SOURCE_DIR}/client/piper/piper_protocol.cc)
  target_include_directories(stwam_fuzz_make_seeds PRIVATE ${PROJECT_SOURCE_DIR} ${PROJECT_SOURCE_DIR}/tests)
  target_link_libraries(stwam_fuzz_make_seeds PRIVATE stwam_fuzz_model_io stwam_server_core stwam_config opencv_core
                        opencv_imgproc opencv_imgcodecs absl::str_format stwam_common)
  stwam_set_warnings(stwam_fuzz_make_seeds)
endif()
