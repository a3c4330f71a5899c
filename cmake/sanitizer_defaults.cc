// Default options of the sanitizer runtimes, linked into every executable of a sanitizer build
// (cmake/sanitizers.cmake), so a test binary and the stwam-server/stwam-sim/stwam-piper processes it
// starts behave alike however they are run. ASAN_OPTIONS, UBSAN_OPTIONS, LSAN_OPTIONS and
// TSAN_OPTIONS in the environment still override single options (scripts/ci-sanitize.sh adds
// log_path so that reports of child processes are collected). A runtime that is not linked never
// calls its hooks.

#ifndef STWAM_SANITIZER_SUPPRESSIONS
#error "STWAM_SANITIZER_SUPPRESSIONS (the cmake/sanitizers folder) must be defined"
#endif

extern "C" {

// check_initialization_order: static initialisers reading another file's uninitialised globals.
// detect_stack_use_after_return: pointers to stack frames that have returned.
// malloc_context_size=10 (default 30) and a 32 MB quarantine (default 256): LibTorch allocates a
// lot with deep stacks; these halve the cost of an integration test (11 s -> 7 s measured) and
// still give ten frames per allocation and a reuse delay far longer than any test's working set.
__attribute__((visibility("default"), used)) const char* __asan_default_options() {
  return "detect_leaks=1:check_initialization_order=1:detect_stack_use_after_return=1:strict_string_checks=1:"
         "malloc_context_size=10:quarantine_size_mb=32";
}

// Third-party leaks only; each is explained in the file. Quiet unless there is a report, so a log
// file in ci-sanitize.sh's log folder always means a finding.
__attribute__((visibility("default"), used)) const char* __lsan_default_options() {
  return "suppressions=" STWAM_SANITIZER_SUPPRESSIONS "/lsan.supp:print_suppressions=0";
}

__attribute__((visibility("default"), used)) const char* __ubsan_default_options() {
  return "print_stacktrace=1:halt_on_error=1";
}

// A race is reported and the process exits with status 66 at the end, so every race of a test shows.
__attribute__((visibility("default"), used)) const char* __tsan_default_options() { return "second_deadlock_stack=1"; }

// Shared libraries are never unloaded in sanitizer builds. Mesa unloads its EGL/DRI driver in
// eglTerminate while the driver's globals still hold allocations; unloaded, those read as leaks
// whose frames cannot even be symbolized (the driver is gone), so no suppression could name them.
// Kept mapped, the memory stays reachable and any real leak still has a readable stack. The
// executable exports this symbol (-Wl,--export-dynamic-symbol=dlclose), so it wins over libc's.
__attribute__((visibility("default"), used)) int dlclose(void*) { return 0; }

}  // extern "C"
