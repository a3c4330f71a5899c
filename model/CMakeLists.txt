# stwam_config: the hyper-parameter structs and their config.json I/O. Torch-free, so the server core and the
# sanitizer and fuzz trees link it without LibTorch.
add_library(stwam_config STATIC config.cc rtc_limits.cc)
target_include_directories(stwam_config PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(stwam_config PRIVATE nlohmann_json::nlohmann_json)
stwam_set_warnings(stwam_config)
if(NOT STWAM_BUILD_MODEL)
  return()
endif()

# stwam_model: the ST-WAM action path in LibTorch. Knows nothing of gRPC, sessions or clients.
file(GLOB STWAM_MODEL_SOURCES CONFIGURE_DEPENDS
  ${CMAKE_CURRENT_SOURCE_DIR}/*.cc
  ${CMAKE_CURRENT_SOURCE_DIR}/io/*.cc
  ${CMAKE_CURRENT_SOURCE_DIR}/encoders/*.cc
  ${CMAKE_CURRENT_SOURCE_DIR}/encoders/qwen3_vl/*.cc
  ${CMAKE_CURRENT_SOURCE_DIR}/mot/*.cc)
list(REMOVE_ITEM STWAM_MODEL_SOURCES ${CMAKE_CURRENT_SOURCE_DIR}/config.cc ${CMAKE_CURRENT_SOURCE_DIR}/rtc_limits.cc)
add_library(stwam_model ${STWAM_MODEL_SOURCES})
target_include_directories(stwam_model PUBLIC ${PROJECT_SOURCE_DIR})
target_include_directories(stwam_model SYSTEM PUBLIC ${TORCH_INCLUDE_DIRS})
target_link_libraries(stwam_model PUBLIC stwam_config ${TORCH_LIBRARIES} nlohmann_json::nlohmann_json)
# The Qwen tokenizer's pre-tokenizer regex has a look-ahead (PCRE2) and NFC normalisation (ICU).
pkg_check_modules(PCRE2 REQUIRED IMPORTED_TARGET libpcre2-8)
pkg_check_modules(ICU_UC REQUIRED IMPORTED_TARGET icu-uc)
target_link_libraries(stwam_model PRIVATE PkgConfig::PCRE2 PkgConfig::ICU_UC)
# File reading (common/file_util.h) and string helpers (absl::EndsWith); neither brings gRPC.
target_link_libraries(stwam_model PRIVATE stwam_common absl::strings)
target_compile_options(stwam_model PUBLIC ${TORCH_CXX_FLAGS})
stwam_set_warnings(stwam_model)
stwam_torch_pch(stwam_model)
# LibTorch 1.x: attention.cc spreads the attention heads over LibTorch's OpenMP pool with at::parallel_for,
# whose OpenMP code is inlined into the caller, so that file is compiled with OpenMP (and without the
# precompiled header, which is not). LibTorch 2.x uses its fused attention there, and a wheel's LibTorch
# brings its own OpenMP runtime, which a second one must not join.
if(DEFINED Torch_VERSION AND Torch_VERSION VERSION_LESS 2)
  find_package(OpenMP REQUIRED COMPONENTS CXX)
  set_source_files_properties(${CMAKE_CURRENT_SOURCE_DIR}/mot/attention.cc PROPERTIES
    SKIP_PRECOMPILE_HEADERS ON COMPILE_OPTIONS "${OpenMP_CXX_FLAGS}")
  target_link_libraries(stwam_model PRIVATE ${OpenMP_CXX_LIBRARIES})
endif()

# stwam_training: datasets, the joint flow loss and the trainer; linked by stwam-train and the tests only.
file(GLOB STWAM_TRAINING_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/training/*.cc)
add_library(stwam_training STATIC ${STWAM_TRAINING_SOURCES})
target_link_libraries(stwam_training PUBLIC stwam_model)
# The encode cache keys its entries by SHA-256 (libcrypto; libssl-dev, which gRPC pulls in anyway).
# Without it the cache is off and stwam-train says so.
find_package(OpenSSL QUIET COMPONENTS Crypto)
if(OpenSSL_FOUND)
  target_link_libraries(stwam_training PRIVATE OpenSSL::Crypto)
  target_compile_definitions(stwam_training PRIVATE STWAM_HAVE_OPENSSL)
endif()
target_precompile_headers(stwam_training REUSE_FROM stwam_model)
stwam_set_warnings(stwam_training)

file(GLOB STWAM_MODEL_TOOLS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/tools/*.cc)
foreach(tool_src ${STWAM_MODEL_TOOLS})
  get_filename_component(tool_name ${tool_src} NAME_WE)
  string(REPLACE "_" "-" tool_bin ${tool_name})
  add_executable(${tool_bin} ${tool_src})
  target_link_libraries(${tool_bin} PRIVATE stwam_model stwam_flags)
  target_precompile_headers(${tool_bin} REUSE_FROM stwam_model)
  stwam_set_warnings(${tool_bin})
endforeach()

# stwam-train draws its loss curve with OpenCV when it is available (it is on Debian; a model-only
# CUDA build may lack it and then writes losses.csv only).
target_link_libraries(stwam-train PRIVATE stwam_training)
find_package(OpenCV QUIET COMPONENTS core imgproc imgcodecs)
if(OpenCV_FOUND)
  target_link_libraries(stwam-train PRIVATE opencv_core opencv_imgproc opencv_imgcodecs)
  target_include_directories(stwam-train SYSTEM PRIVATE ${OpenCV_INCLUDE_DIRS})
  target_compile_definitions(stwam-train PRIVATE STWAM_HAVE_OPENCV)
endif()
