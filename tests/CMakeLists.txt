include(GoogleTest)

# One test binary per part keeps link time low and lets ctest run parts in parallel.
# Tests that read ../shared fixtures carry the `parity` label; the rest are `unit`.
file(GLOB STWAM_MODEL_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/model/*_test.cc)
list(REMOVE_ITEM STWAM_MODEL_TEST_SOURCES ${CMAKE_CURRENT_SOURCE_DIR}/model/device_parity_test.cc)
add_executable(stwam_model_tests ${STWAM_MODEL_TEST_SOURCES} ${CMAKE_CURRENT_SOURCE_DIR}/test_util.cc
               ${CMAKE_CURRENT_SOURCE_DIR}/fixture_config.cc)
target_link_libraries(stwam_model_tests PRIVATE stwam_training GTest::gtest GTest::gtest_main)
target_include_directories(stwam_model_tests PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
target_precompile_headers(stwam_model_tests REUSE_FROM stwam_model)
stwam_set_warnings(stwam_model_tests)
target_compile_definitions(stwam_model_tests PRIVATE
  STWAM_DEFAULT_PARITY_DIR="${PROJECT_SOURCE_DIR}/../shared/fixtures/parity")

# ParityDevice.* in a binary of its own, linking stwam_model only: scripts/gpu-check.sh builds just this one
# against a CUDA LibTorch (the whole model suite would cost minutes of GPU-machine time to compile).
add_executable(stwam_device_tests ${CMAKE_CURRENT_SOURCE_DIR}/model/device_parity_test.cc
               ${CMAKE_CURRENT_SOURCE_DIR}/test_util.cc ${CMAKE_CURRENT_SOURCE_DIR}/fixture_config.cc)
target_link_libraries(stwam_device_tests PRIVATE stwam_model GTest::gtest GTest::gtest_main)
target_include_directories(stwam_device_tests PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
target_precompile_headers(stwam_device_tests REUSE_FROM stwam_model)
stwam_set_warnings(stwam_device_tests)
target_compile_definitions(stwam_device_tests PRIVATE
  STWAM_DEFAULT_PARITY_DIR="${PROJECT_SOURCE_DIR}/../shared/fixtures/parity")
gtest_discover_tests(stwam_device_tests PROPERTIES LABELS "parity" DISCOVERY_TIMEOUT 60)

# stwam-bench --print_config: the resolved config.json that another implementation builds the same model
# from (scripts/bench-official.py --preset); the preset's sizes and the --cair switch must show in it.
add_test(NAME tools.stwam_bench_print_config COMMAND stwam-bench --preset=paper-libero --print_config)
set_tests_properties(tools.stwam_bench_print_config PROPERTIES LABELS "unit"
                     PASS_REGULAR_EXPRESSION "\"image_width\": 448")
add_test(NAME tools.stwam_bench_print_config_cair COMMAND stwam-bench --preset=demo --cair --print_config)
set_tests_properties(tools.stwam_bench_print_config_cair PROPERTIES LABELS "unit"
                     PASS_REGULAR_EXPRESSION "\"cair\": {[^}]*\"enabled\": true")
# --batch=1,2: every size on one model, the reports in --batch order.
add_test(NAME tools.stwam_bench_batch_list
         COMMAND stwam-bench --preset=tiny --batch=1,2 --iters=1 --warmup=0 --threads=1 --json)
set_tests_properties(tools.stwam_bench_batch_list PROPERTIES LABELS "unit"
                     PASS_REGULAR_EXPRESSION "^\\[.*\"batch\": 1,.*\"batch\": 2,.*\\]")
# --rtc: guided real-time chunking timed beside plain sampling, with its d and s and the ratio.
add_test(NAME tools.stwam_bench_rtc
         COMMAND stwam-bench --preset=tiny --iters=1 --warmup=0 --threads=1 --json --rtc --rtc_delay=3)
set_tests_properties(tools.stwam_bench_rtc PROPERTIES LABELS "unit"
                     PASS_REGULAR_EXPRESSION "\"rtc\": {[^}]*\"delay\": 3,[^}]*\"execution_horizon\": 10,")
add_test(NAME tools.stwam_bench_rtc_delay_limit COMMAND stwam-bench --preset=tiny --rtc --rtc_delay=17)
set_tests_properties(tools.stwam_bench_rtc_delay_limit PROPERTIES LABELS "unit"
                     PASS_REGULAR_EXPRESSION "--rtc_delay 17 must be <= action_horizon / 2")

# Python 3 (standard library; the deploy checks also PyYAML) for the script tests below, the system's first.
find_program(STWAM_PYTHON NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
if(NOT STWAM_PYTHON)
  find_program(STWAM_PYTHON NAMES python3)
endif()

# scripts/gpu_check.py (env.json, summary.json, --stage_deps of scripts/gpu-check.sh) on synthetic inputs.
if(STWAM_PYTHON)
  add_test(NAME tools.gpu_check COMMAND ${STWAM_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/tools/gpu_check_test.py)
  set_tests_properties(tools.gpu_check PROPERTIES LABELS "unit" ENVIRONMENT "PYTHONDONTWRITEBYTECODE=1")
  # scripts/compare-rollouts.py (a policy's rollouts against the expert's) on synthetic recordings.
  add_test(NAME tools.compare_rollouts COMMAND ${STWAM_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/tools/compare_rollouts_test.py)
  set_tests_properties(tools.compare_rollouts PROPERTIES LABELS "unit" ENVIRONMENT "PYTHONDONTWRITEBYTECODE=1")
endif()

# Torch-free wrapper around the real libsentencepiece (it must never share a process with
# LibTorch); the tokenizer tests run it as a subprocess to compare ids.
if(TARGET PkgConfig::SENTENCEPIECE)
  add_executable(spm_reference ${CMAKE_CURRENT_SOURCE_DIR}/tools/spm_reference.cc)
  target_link_libraries(spm_reference PRIVATE PkgConfig::SENTENCEPIECE)
  stwam_set_warnings(spm_reference)
  add_dependencies(stwam_model_tests spm_reference)
  target_compile_definitions(stwam_model_tests PRIVATE STWAM_SPM_REFERENCE="$<TARGET_FILE:spm_reference>")
endif()

# Parity tests are named Parity*.* so they can be labelled separately.
gtest_discover_tests(stwam_model_tests TEST_FILTER "-Parity*" PROPERTIES LABELS "unit" DISCOVERY_TIMEOUT 60
                     TEST_LIST stwam_model_unit_tests)
gtest_discover_tests(stwam_model_tests TEST_FILTER "Parity*" PROPERTIES LABELS "parity" DISCOVERY_TIMEOUT 60
                     TEST_LIST stwam_model_parity_tests)

# The helpers of common/ (flags, file reading): torch- and gRPC-free.
file(GLOB STWAM_COMMON_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/common/*_test.cc)
add_executable(stwam_common_tests ${STWAM_COMMON_TEST_SOURCES})
target_link_libraries(stwam_common_tests PRIVATE stwam_common stwam_flags GTest::gtest GTest::gtest_main)
stwam_set_warnings(stwam_common_tests)
gtest_discover_tests(stwam_common_tests PROPERTIES LABELS "unit" DISCOVERY_TIMEOUT 60)

# Command lines of every binary (tests/cli/cli_test.py): --help lists the binary's own flags, --version,
# the `--flag value` form and usage errors (exit 2). One test per binary; one this configuration does
# not build (stwam-sim without MuJoCo, the server's without STWAM_BUILD_SERVER, ...) reports a skip.
if(STWAM_PYTHON)
  foreach(bin stwam-server stwam-loadgen stwam-health stwam-sim stwam-piper stwam-bench stwam-train stwam-act)
    if(TARGET ${bin})
      set(binary $<TARGET_FILE:${bin}>)
    else()
      set(binary "")
    endif()
    add_test(NAME cli.${bin} COMMAND ${STWAM_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/cli/cli_test.py ${bin}
                                     --binary=${binary})
    set_tests_properties(cli.${bin} PROPERTIES LABELS "unit" TIMEOUT 120 SKIP_RETURN_CODE 77
                         ENVIRONMENT "PYTHONDONTWRITEBYTECODE=1")
  endforeach()
else()
  message(STATUS "python3 not found: the command-line checks (tests/cli) are not registered")
endif()

# Server tests: a separate, torch-free binary. Unit tests need no model; ServerIntegration* suites
# start a real `stwam-server --preset tiny` process and carry the `integration` label.
if(STWAM_BUILD_SERVER)
  file(GLOB STWAM_SERVER_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/server/*_test.cc)
  add_executable(stwam_server_tests ${STWAM_SERVER_TEST_SOURCES} ${CMAKE_CURRENT_SOURCE_DIR}/server/server_process.cc)
  target_link_libraries(stwam_server_tests PRIVATE stwam_server_core stwam_health_proto nlohmann_json::nlohmann_json
                        opencv_core opencv_imgproc opencv_imgcodecs PkgConfig::HTTPLIB GTest::gtest GTest::gtest_main)
  target_include_directories(stwam_server_tests PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
  stwam_set_warnings(stwam_server_tests)
  if(TARGET stwam-server)
    add_dependencies(stwam_server_tests stwam-server)
    target_compile_definitions(stwam_server_tests PRIVATE STWAM_SERVER_BINARY="$<TARGET_FILE:stwam-server>")
  endif()
  if(TARGET stwam-loadgen)
    add_dependencies(stwam_server_tests stwam-loadgen)
    target_compile_definitions(stwam_server_tests PRIVATE STWAM_LOADGEN_BINARY="$<TARGET_FILE:stwam-loadgen>")
  endif()
  gtest_discover_tests(stwam_server_tests TEST_FILTER "-ServerIntegration*" PROPERTIES LABELS "unit"
                       DISCOVERY_TIMEOUT 60 TEST_LIST stwam_server_unit_tests)
  gtest_discover_tests(stwam_server_tests TEST_FILTER "ServerIntegration*" PROPERTIES LABELS "integration"
                       DISCOVERY_TIMEOUT 60 TEST_LIST stwam_server_integration_tests)
endif()

# Client tests: a separate, torch-free binary. ClientIntegration* suites start a real
# `stwam-server --preset tiny` process and run stwam-sim against it; they carry the `integration`
# label, all others `unit`.
if(STWAM_BUILD_CLIENTS AND TARGET stwam_client)
  file(GLOB STWAM_CLIENT_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/client/*_test.cc)
  if(NOT TARGET stwam_piper)
    list(FILTER STWAM_CLIENT_TEST_SOURCES EXCLUDE REGEX "/piper_[^/]*_test\\.cc$")
  endif()
  if(NOT TARGET stwam_sim)  # No MuJoCo/OSMesa: library tests only.
    list(FILTER STWAM_CLIENT_TEST_SOURCES EXCLUDE REGEX "/sim_[^/]*_test\\.cc$")
  endif()
  add_executable(stwam_client_tests ${STWAM_CLIENT_TEST_SOURCES} ${CMAKE_CURRENT_SOURCE_DIR}/server/server_process.cc)
  target_link_libraries(stwam_client_tests PRIVATE stwam_client stwam_connection_flags stwam_executor_flags stwam_health_proto
                        nlohmann_json::nlohmann_json opencv_core opencv_imgproc opencv_imgcodecs GTest::gtest
                        GTest::gtest_main)
  if(TARGET stwam_sim)
    target_link_libraries(stwam_client_tests PRIVATE stwam_sim)
  endif()
  target_include_directories(stwam_client_tests PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
  stwam_set_warnings(stwam_client_tests)
  if(TARGET stwam_piper)  # tests/client/piper_*_test.cc
    target_link_libraries(stwam_client_tests PRIVATE stwam_piper)
    add_dependencies(stwam_client_tests stwam-piper)
    target_compile_definitions(stwam_client_tests PRIVATE STWAM_PIPER_BINARY="$<TARGET_FILE:stwam-piper>"
                               STWAM_PIPER_SDK_VECTORS="${CMAKE_CURRENT_SOURCE_DIR}/data/piper_sdk_vectors.json")
  endif()
  if(TARGET stwam-server)
    add_dependencies(stwam_client_tests stwam-server)
    target_compile_definitions(stwam_client_tests PRIVATE STWAM_SERVER_BINARY="$<TARGET_FILE:stwam-server>")
  endif()
  if(TARGET stwam-sim)
    add_dependencies(stwam_client_tests stwam-sim)
    target_compile_definitions(stwam_client_tests PRIVATE STWAM_SIM_BINARY="$<TARGET_FILE:stwam-sim>")
  endif()
  gtest_discover_tests(stwam_client_tests TEST_FILTER "-ClientIntegration*" PROPERTIES LABELS "unit"
                       DISCOVERY_TIMEOUT 60 TEST_LIST stwam_client_unit_tests)
  gtest_discover_tests(stwam_client_tests TEST_FILTER "ClientIntegration*" PROPERTIES LABELS "integration"
                       DISCOVERY_TIMEOUT 60 TEST_LIST stwam_client_integration_tests)
endif()

# Deployment checks: Python scripts in tests/deploy/ (standard library + PyYAML), run with
# the system interpreter. `unit`: promtool/YAML/JSON/nginx -t checks of deploy/ and docker/;
# `integration`: real Prometheus, nginx and stwam-server processes. Each exits 77 (reported as
# skipped, with the reason) when prometheus, nginx or a binary is missing.
if(STWAM_BUILD_SERVER)
  if(STWAM_PYTHON)
    set(STWAM_DEPLOY_DIR ${CMAKE_CURRENT_SOURCE_DIR}/deploy)
    set(STWAM_DEPLOY_ENV "PYTHONDONTWRITEBYTECODE=1" "STWAM_SOURCE_DIR=${PROJECT_SOURCE_DIR}"
                         "STWAM_HEALTH_BINARY=$<TARGET_FILE:stwam-health>"
                         "STWAM_LOADGEN_BINARY=$<TARGET_FILE:stwam-loadgen>")
    if(TARGET stwam-server)
      list(APPEND STWAM_DEPLOY_ENV "STWAM_SERVER_BINARY=$<TARGET_FILE:stwam-server>")
    endif()
    if(TARGET stwam-sim)  # nginx_affinity runs the simulator through the proxy.
      list(APPEND STWAM_DEPLOY_ENV "STWAM_SIM_BINARY=$<TARGET_FILE:stwam-sim>")
    endif()
    foreach(check promtool-config promtool-rules yaml dashboard metric-names nginx-config)
      add_test(NAME deploy.config.${check} COMMAND ${STWAM_PYTHON} ${STWAM_DEPLOY_DIR}/config_check.py ${check})
      set_tests_properties(deploy.config.${check} PROPERTIES LABELS "unit" TIMEOUT 120 SKIP_RETURN_CODE 77
                           ENVIRONMENT "${STWAM_DEPLOY_ENV}")
    endforeach()
    foreach(test health_probe prometheus_scrape nginx_affinity)
      add_test(NAME deploy.${test} COMMAND ${STWAM_PYTHON} ${STWAM_DEPLOY_DIR}/${test}_test.py)
      set_tests_properties(deploy.${test} PROPERTIES LABELS "integration" TIMEOUT 240 SKIP_RETURN_CODE 77
                           ENVIRONMENT "${STWAM_DEPLOY_ENV}")
    endforeach()
    # Soak: 64 sessions through stwam-loadgen against the tiny preset; CI runs 30 s,
    # scripts/soak.py --duration_s=N runs it longer. Checks errors, p99 and flat resident memory.
    if(TARGET stwam-server)
      add_test(NAME soak.short COMMAND ${STWAM_PYTHON} ${PROJECT_SOURCE_DIR}/scripts/soak.py
               --server_binary=$<TARGET_FILE:stwam-server> --loadgen_binary=$<TARGET_FILE:stwam-loadgen>
               --sessions=64 --duration_s=30 --out=${CMAKE_CURRENT_BINARY_DIR}/soak-short)
      set_tests_properties(soak.short PROPERTIES LABELS "integration" TIMEOUT 300 ENVIRONMENT "PYTHONDONTWRITEBYTECODE=1")
    endif()
  else()
    message(STATUS "python3 not found: the deploy/ checks (tests/deploy) are not registered")
  endif()
endif()

# ThreadSanitizer tree (preset `tsan`): only the concurrent server parts and their tests,
# built from source without gRPC, OpenCV or the model, so the tsan build stays small and what TSan
# sees is (nearly) all instrumented.
if(STWAM_BUILD_SERVER AND STWAM_SANITIZE MATCHES "thread")
  set(STWAM_CONCURRENCY_TEST_SOURCES dynamic_batcher_test.cc session_store_test.cc frame_history_test.cc
                                     shared_cache_test.cc)
  list(TRANSFORM STWAM_CONCURRENCY_TEST_SOURCES PREPEND ${CMAKE_CURRENT_SOURCE_DIR}/server/)
  add_executable(stwam_concurrency_tests ${STWAM_CONCURRENCY_TEST_SOURCES}
                 ${PROJECT_SOURCE_DIR}/server/batch_policy.cc ${PROJECT_SOURCE_DIR}/server/dynamic_batcher.cc
                 ${PROJECT_SOURCE_DIR}/server/frame_history.cc ${PROJECT_SOURCE_DIR}/server/model_backend.cc
                 ${PROJECT_SOURCE_DIR}/server/session_store.cc)
  target_include_directories(stwam_concurrency_tests PRIVATE ${PROJECT_SOURCE_DIR} ${CMAKE_CURRENT_SOURCE_DIR})
  target_link_libraries(stwam_concurrency_tests PRIVATE stwam_config absl::status absl::statusor nlohmann_json::nlohmann_json
                        GTest::gtest GTest::gtest_main)
  stwam_set_warnings(stwam_concurrency_tests)
  gtest_discover_tests(stwam_concurrency_tests PROPERTIES LABELS "concurrency" DISCOVERY_TIMEOUT 60)
endif()
