// Small helpers shared by the libFuzzer targets in tests/fuzz.
#pragma once

#include <cstdio>
#include <cstdlib>

namespace stwam::fuzz {

// STWAM_FUZZ_VERBOSE=1: targets print what each input did (to check that seeds reach deep code).
inline bool Verbose() {
  static const bool verbose = std::getenv("STWAM_FUZZ_VERBOSE") != nullptr;
  return verbose;
}

}  // namespace stwam::fuzz

// A property the target checks on top of "no crash": a violation aborts, which libFuzzer reports as
// a crash and saves the input.
#define FUZZ_CHECK(cond, ...)                                                            \
  do {                                                                                   \
    if (!(cond)) {                                                                       \
      std::fprintf(stderr, "%s:%d: FUZZ_CHECK(%s) failed: ", __FILE__, __LINE__, #cond); \
      std::fprintf(stderr, __VA_ARGS__);                                                 \
      std::fprintf(stderr, "\n");                                                        \
      std::abort();                                                                      \
    }                                                                                    \
  } while (0)
