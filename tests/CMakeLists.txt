include(GoogleTest)

# One test binary per part keeps link time low and lets ctest run parts in parallel.
# Tests that read ../shared fixtures carry the `parity` label; the rest are `unit`.
file(GLOB STWAM_MODEL_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/model/*_test.cc)
add_executable(stwam_model_tests ${STWAM_MODEL_TEST_SOURCES} ${CMAKE_CURRENT_SOURCE_DIR}/test_util.cc)
target_link_libraries(stwam_model_tests PRIVATE stwam_model GTest::gtest GTest::gtest_main)
target_include_directories(stwam_model_tests PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
target_precompile_headers(stwam_model_tests REUSE_FROM stwam_model)
stwam_set_warnings(stwam_model_tests)
target_compile_definitions(stwam_model_tests PRIVATE
  STWAM_DEFAULT_PARITY_DIR="${PROJECT_SOURCE_DIR}/../shared/fixtures/parity")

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

# Server tests: a separate, torch-free binary. Unit tests need no model; ServerIntegration* suites
# start a real `stwam-server --preset tiny` process and carry the `integration` label.
if(STWAM_BUILD_SERVER)
  file(GLOB STWAM_SERVER_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/server/*_test.cc)
  add_executable(stwam_server_tests ${STWAM_SERVER_TEST_SOURCES} ${CMAKE_CURRENT_SOURCE_DIR}/server/server_process.cc
                 ${PROJECT_SOURCE_DIR}/model/config.cc)
  target_link_libraries(stwam_server_tests PRIVATE stwam_server_core stwam_health_proto nlohmann_json::nlohmann_json
                        opencv_core opencv_imgproc opencv_imgcodecs GTest::gtest GTest::gtest_main)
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
