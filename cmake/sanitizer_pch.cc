// The one (empty) source of the precompiled-header provider targets of cmake/sanitizers.cmake.
