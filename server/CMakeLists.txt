# The policy server. `stwam_server_core` is torch-free (sessions, batching, decoding, metrics, the
# gRPC service); `stwam_server_policy` is the one LibTorch translation unit that adapts
# stwam::Policy to the ModelBackend interface.
add_library(stwam_server_core STATIC
  auth.cc
  batch_policy.cc
  dynamic_batcher.cc
  frame_history.cc
  image_decoder.cc
  logging.cc
  metrics.cc
  metrics_http.cc
  model_backend.cc
  observation.cc
  policy_service.cc
  session_store.cc
  stream_session.cc)
target_include_directories(stwam_server_core PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(stwam_server_core
  PUBLIC stwam_config stwam_proto gRPC::grpc++ absl::status absl::statusor prometheus-cpp::core spdlog::spdlog
  PRIVATE opencv_core opencv_imgcodecs PkgConfig::HTTPLIB)
stwam_set_warnings(stwam_server_core)

# The policy-backed model backend and the server binary need stwam::Policy (STWAM_BUILD_MODEL).
if(TARGET stwam_model)
  add_library(stwam_server_policy STATIC policy_backend.cc)
  target_link_libraries(stwam_server_policy PRIVATE stwam_model absl::statusor)
  target_precompile_headers(stwam_server_policy REUSE_FROM stwam_model)
  stwam_set_warnings(stwam_server_policy)

  add_executable(stwam-server server_main.cc)
  target_link_libraries(stwam-server PRIVATE stwam_server_core stwam_server_policy stwam_model gRPC::grpc++_reflection
                        stwam_common stwam_flags absl::strings)
  stwam_set_warnings(stwam-server)
  # Served when neither --model_dir nor --preset is given (STWAM_MODEL_DIR overrides it).
  target_compile_definitions(stwam-server PRIVATE STWAM_DEFAULT_MODEL_DIR="${PROJECT_SOURCE_DIR}/models/default")
endif()

# The load generator is a client of the server (stwam_client, client/CMakeLists.txt): no LibTorch.
add_executable(stwam-loadgen tools/loadgen.cc)
target_link_libraries(stwam-loadgen PRIVATE stwam_client stwam_connection_flags stwam_flags nlohmann_json::nlohmann_json)
stwam_set_warnings(stwam-loadgen)

# grpc.health.v1 probe for container health checks: gRPC, the health stub and the flags helper.
add_executable(stwam-health tools/health_probe.cc)
target_link_libraries(stwam-health PRIVATE stwam_health_proto gRPC::grpc++ stwam_common stwam_flags)
stwam_set_warnings(stwam-health)
