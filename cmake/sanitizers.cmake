# Sanitizer builds: -DSTWAM_SANITIZE=address,undefined (presets `asan`) or thread (`tsan`).
#
# The flags go to the project's torch-free targets only: the server core, the clients, the proto
# libraries, the binaries and the test binaries. Targets that precompile or reuse the LibTorch
# header (stwam_model, stwam_server_policy, stwam_model_tests, the model tools) stay uninstrumented
# so that their compile commands equal the main build's: with CCACHE_BASEDIR set to the project
# root and build folders at the same depth (build/ci, build/asan), ccache serves them from the main
# build (Debian's LibTorch is not instrumented anyway, so little is lost). Every executable links
# the sanitizer runtime and cmake/sanitizer_defaults.cc (default options and suppressions), so
# sanitized processes started by tests (stwam-server, stwam-sim, stwam-piper) behave the same.
set(STWAM_SANITIZE "" CACHE STRING "Sanitizers for the torch-free targets (-fsanitize= list, e.g. address,undefined or thread); empty: none")
option(STWAM_SANITIZE_TORCH "Instrument the LibTorch targets too (slow to build, no ccache sharing with the main build)" OFF)

if(STWAM_SANITIZE)
  if(STWAM_SANITIZE MATCHES "thread" AND STWAM_SANITIZE MATCHES "address|leak")
    message(FATAL_ERROR "STWAM_SANITIZE=${STWAM_SANITIZE}: ThreadSanitizer cannot be combined with AddressSanitizer")
  endif()
  # AddressSanitizer at -O0: GCC's ASan instrumentation at -O1 doubles the compile time of the gRPC
  # and test files (measured: 57 s vs 28 s CPU for server_integration_test.cc), and the tests wait
  # on processes and sockets more than they compute. ThreadSanitizer keeps -O1 (its tree is small,
  # its run time is not). -g1: line numbers in reports. UB aborts (no recovery) so a test fails.
  if(STWAM_SANITIZE MATCHES "address")
    set(STWAM_SANITIZE_OPT -O0)
  else()
    set(STWAM_SANITIZE_OPT -O1)
  endif()
  set(STWAM_SANITIZE_COMPILE_OPTIONS -fsanitize=${STWAM_SANITIZE} -fno-omit-frame-pointer ${STWAM_SANITIZE_OPT} -g1)
  if(STWAM_SANITIZE MATCHES "undefined")
    list(APPEND STWAM_SANITIZE_COMPILE_OPTIONS -fno-sanitize-recover=undefined)
  endif()
  # dlclose is exported so that the no-op one of sanitizer_defaults.cc replaces libc's for libraries
  # loaded at run time (see there).
  set(STWAM_SANITIZE_LINK_OPTIONS -fsanitize=${STWAM_SANITIZE} -Wl,--export-dynamic-symbol=dlclose)
  message(STATUS "Sanitizers: ${STWAM_SANITIZE} (LibTorch targets instrumented: ${STWAM_SANITIZE_TORCH})")

  function(_stwam_sanitize_collect_targets dir out)
    get_property(targets DIRECTORY ${dir} PROPERTY BUILDSYSTEM_TARGETS)
    get_property(subdirs DIRECTORY ${dir} PROPERTY SUBDIRECTORIES)
    foreach(sub ${subdirs})
      _stwam_sanitize_collect_targets(${sub} sub_targets)
      list(APPEND targets ${sub_targets})
    endforeach()
    set(${out} ${targets} PARENT_SCOPE)
  endfunction()

  # Runs once every directory is processed (deferred below), so it sees all targets.
  function(_stwam_sanitize_apply)
    _stwam_sanitize_collect_targets(${PROJECT_SOURCE_DIR} targets)
    # Compiled once, uninstrumented (the runtimes call these hooks while they start up).
    add_library(stwam_sanitizer_defaults OBJECT ${PROJECT_SOURCE_DIR}/cmake/sanitizer_defaults.cc)
    target_compile_definitions(stwam_sanitizer_defaults PRIVATE
                               STWAM_SANITIZER_SUPPRESSIONS="${PROJECT_SOURCE_DIR}/cmake/sanitizers")
    foreach(target ${targets})
      get_target_property(type ${target} TYPE)
      if(NOT type MATCHES "^(EXECUTABLE|STATIC_LIBRARY|SHARED_LIBRARY|MODULE_LIBRARY|OBJECT_LIBRARY)$")
        continue()
      endif()
      get_target_property(pch ${target} PRECOMPILE_HEADERS)
      get_target_property(pch_from ${target} PRECOMPILE_HEADERS_REUSE_FROM)
      if(STWAM_SANITIZE_TORCH OR (NOT pch AND NOT pch_from))
        target_compile_options(${target} PRIVATE ${STWAM_SANITIZE_COMPILE_OPTIONS})
      endif()
      if(type MATCHES "^(EXECUTABLE|SHARED_LIBRARY|MODULE_LIBRARY)$")
        target_link_options(${target} PRIVATE ${STWAM_SANITIZE_LINK_OPTIONS})
      endif()
      if(type STREQUAL "EXECUTABLE")
        target_sources(${target} PRIVATE $<TARGET_OBJECTS:stwam_sanitizer_defaults>)
      endif()
    endforeach()
  endfunction()
  cmake_language(DEFER DIRECTORY ${PROJECT_SOURCE_DIR} CALL _stwam_sanitize_apply)
endif()
