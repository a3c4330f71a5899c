# Helpers every part links: neither LibTorch nor gRPC, so model/, server/ and client/ targets alike
# may use them.
#   stwam_common  whole-file reading (standard library only; the model library links it)
#   stwam_flags   abseil flag parsing with the project's usage config and checks (every binary)
add_library(stwam_common STATIC file_util.cc)
target_include_directories(stwam_common PUBLIC ${PROJECT_SOURCE_DIR})
stwam_set_warnings(stwam_common)

add_library(stwam_flags STATIC flags.cc)
target_include_directories(stwam_flags PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(stwam_flags PUBLIC absl::flags absl::flags_parse absl::flags_usage absl::flags_reflection
                      absl::strings)
target_compile_definitions(stwam_flags PRIVATE STWAM_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
                           STWAM_VERSION="${PROJECT_VERSION}")
stwam_set_warnings(stwam_flags)
