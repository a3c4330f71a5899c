# Generated C++ for the wire protocol. `stwam_proto` (stwam.v1 messages and PolicyService stubs) is
# used by the server and clients; `stwam_health_proto` (grpc.health.v1 client stub) only by clients
# and tests, since the server uses gRPC's built-in health service.
find_program(STWAM_GRPC_CPP_PLUGIN grpc_cpp_plugin REQUIRED)

set(STWAM_PROTO_OUT ${CMAKE_CURRENT_BINARY_DIR})

# stwam_grpc_proto_library(<target> <proto path relative to this dir>...)
function(stwam_grpc_proto_library target)
  set(srcs)
  foreach(proto ${ARGN})
    string(REGEX REPLACE "\\.proto$" "" base ${proto})
    set(outs ${STWAM_PROTO_OUT}/${base}.pb.cc ${STWAM_PROTO_OUT}/${base}.pb.h
             ${STWAM_PROTO_OUT}/${base}.grpc.pb.cc ${STWAM_PROTO_OUT}/${base}.grpc.pb.h)
    add_custom_command(
      OUTPUT ${outs}
      COMMAND ${Protobuf_PROTOC_EXECUTABLE} --proto_path=${CMAKE_CURRENT_SOURCE_DIR}
              --cpp_out=${STWAM_PROTO_OUT} --grpc_out=${STWAM_PROTO_OUT}
              --plugin=protoc-gen-grpc=${STWAM_GRPC_CPP_PLUGIN} ${CMAKE_CURRENT_SOURCE_DIR}/${proto}
      DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/${proto} ${STWAM_GRPC_CPP_PLUGIN}
      COMMENT "protoc ${proto}"
      VERBATIM)
    list(APPEND srcs ${STWAM_PROTO_OUT}/${base}.pb.cc ${STWAM_PROTO_OUT}/${base}.grpc.pb.cc)
  endforeach()
  add_library(${target} STATIC ${srcs})
  target_include_directories(${target} SYSTEM PUBLIC ${STWAM_PROTO_OUT})
  target_link_libraries(${target} PUBLIC protobuf::libprotobuf gRPC::grpc++)
  set_target_properties(${target} PROPERTIES POSITION_INDEPENDENT_CODE ON)
endfunction()

stwam_grpc_proto_library(stwam_proto stwam/v1/policy.proto)
stwam_grpc_proto_library(stwam_health_proto grpc/health/v1/health.proto)
