# Clients of the policy server. Nothing here may link LibTorch: thin clients run on a robot's
# small computer (check: `ldd build/client/stwam-sim build/tests/stwam_client_tests | grep -E "libtorch|libc10"` is empty).
# The library is built with the server too (stwam-loadgen is its client); the simulator and the
# Piper client only with STWAM_BUILD_CLIENTS.
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs)

# Library: PolicyClient (channel, sessions, streaming), image encoding, chunk executor.
add_library(stwam_client STATIC policy_client.cc image_encoding.cc chunk_executor.cc)
target_include_directories(stwam_client PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(stwam_client PUBLIC stwam_proto gRPC::grpc++ absl::status absl::statusor
                      PRIVATE stwam_common opencv_core opencv_imgproc opencv_imgcodecs)
stwam_set_warnings(stwam_client)

# The connection flags of every client binary (--server, --tls*, --auth_token_file, timeouts) and the
# ClientOptions they make (connection_flags.h).
add_library(stwam_connection_flags STATIC connection_flags.cc)
target_link_libraries(stwam_connection_flags PUBLIC stwam_client absl::flags)
stwam_set_warnings(stwam_connection_flags)

# The chunk-execution flags of the robot-driving clients (--replan_steps, --prefetch*, --aggregation,
# --average_decay, --rtc, --track_delay) and the ExecutorOptions they make (executor_flags.h).
add_library(stwam_executor_flags STATIC executor_flags.cc)
target_link_libraries(stwam_executor_flags PUBLIC stwam_client absl::flags)
stwam_set_warnings(stwam_executor_flags)

if(NOT STWAM_BUILD_CLIENTS)
  return()
endif()
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs videoio)

# The MuJoCo simulator client. Debian's libmujoco-dev ships a CMake config (target mujoco::mujoco);
# fall back to a plain library search elsewhere. OSMesa comes through pkg-config; EGL is loaded at
# run time (dlopen), so it is not a link dependency.
find_package(mujoco CONFIG QUIET)
if(NOT TARGET mujoco::mujoco)
  find_path(STWAM_MUJOCO_INCLUDE mujoco/mujoco.h)
  find_library(STWAM_MUJOCO_LIB mujoco)
  if(STWAM_MUJOCO_INCLUDE AND STWAM_MUJOCO_LIB)
    add_library(mujoco::mujoco UNKNOWN IMPORTED)
    set_target_properties(mujoco::mujoco PROPERTIES IMPORTED_LOCATION ${STWAM_MUJOCO_LIB}
                          INTERFACE_INCLUDE_DIRECTORIES ${STWAM_MUJOCO_INCLUDE})
  endif()
endif()
pkg_check_modules(OSMESA IMPORTED_TARGET osmesa)

if(TARGET mujoco::mujoco AND TARGET PkgConfig::OSMESA)
  add_library(stwam_sim STATIC sim/scene.cc sim/env.cc sim/tasks.cc sim/render.cc sim/shift.cc sim/episode_writer.cc)
  target_include_directories(stwam_sim PUBLIC ${PROJECT_SOURCE_DIR})
  target_link_libraries(stwam_sim PUBLIC mujoco::mujoco PRIVATE PkgConfig::OSMESA nlohmann_json::nlohmann_json
                        ${CMAKE_DL_LIBS})
  stwam_set_warnings(stwam_sim)

  add_executable(stwam-sim sim/sim_main.cc)
  target_link_libraries(stwam-sim PRIVATE stwam_sim stwam_client stwam_connection_flags stwam_executor_flags stwam_flags
                        nlohmann_json::nlohmann_json opencv_core opencv_imgproc opencv_videoio absl::strings)
  stwam_set_warnings(stwam-sim)
else()
  message(STATUS "stwam-sim disabled: MuJoCo (libmujoco-dev) or OSMesa (pkg-config osmesa) not found")
endif()

# ---- The Agilex Piper real-robot client: library stwam_piper, binary stwam-piper. ----
add_subdirectory(piper)
