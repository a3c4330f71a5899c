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

# Parity tests are named Parity*.* so they can be labelled separately.
gtest_discover_tests(stwam_model_tests TEST_FILTER "-Parity*" PROPERTIES LABELS "unit" DISCOVERY_TIMEOUT 60
                     TEST_LIST stwam_model_unit_tests)
gtest_discover_tests(stwam_model_tests TEST_FILTER "Parity*" PROPERTIES LABELS "parity" DISCOVERY_TIMEOUT 60
                     TEST_LIST stwam_model_parity_tests)
