# stwam-piper: the Agilex Piper real-robot client. Torch-free like the rest of client/.
find_package(Threads REQUIRED)
add_library(stwam_piper STATIC piper_protocol.cc can_bus.cc sim_piper.cc cameras.cc arm_link.cc target_mailbox.cc
            safety_monitor.cc clamps.cc piper_controller.cc)
target_include_directories(stwam_piper PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(stwam_piper PUBLIC stwam_client absl::status absl::statusor absl::strings
                      PRIVATE opencv_core opencv_imgproc opencv_videoio Threads::Threads)
stwam_set_warnings(stwam_piper)

add_executable(stwam-piper piper_main.cc)
target_link_libraries(stwam-piper PRIVATE stwam_piper stwam_client stwam_connection_flags stwam_executor_flags stwam_flags)
stwam_set_warnings(stwam-piper)
