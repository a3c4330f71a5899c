// Command-line flags of every stwam binary: abseil flags (absl::Flag, ABSL_FLAG) parsed by
// ParseFlags, plus the checks the binaries share. Torch- and gRPC-free.
//
//   ABSL_FLAG(int, batch, 1, "queries per Act call (>= 1)");
//   int main(int argc, char** argv) {
//     stwam::ParseFlags(argc, argv, "Per-stage latency of the ST-WAM action path");
//     const int batch = stwam::GetFlagAtLeast(FLAGS_batch, 1);
//
// Exit status of every binary for what is wrong with its command line: 2, with the problem on
// stderr; --help, --helpfull and --version exit 0.
#pragma once

#include <string>
#include <type_traits>

#include "absl/flags/commandlineflag.h"
#include "absl/flags/flag.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/string_view.h"

namespace stwam {

// Installs the usage config (below), sets `usage` as the program's usage message and parses argv
// with absl::ParseCommandLine. Call first thing in main, before any thread starts; a later call
// parses again but keeps the first call's usage message.
//   --help / --helpshort / --helppackage list every flag the binary defines (abseil's own flags, such
//   as --flagfile, only under --helpfull), grouped by source file relative to the repository.
//   --version prints "<program> <project version>".
// Exits 2 for an unknown flag, a value the flag's type rejects or a positional argument; 0 after
// printing help or the version.
void ParseFlags(int argc, char** argv, absl::string_view usage);

// Prints "<program>: <message>" to stderr and exits 2. For checks after ParseFlags.
[[noreturn]] void FlagError(absl::string_view message);

// Whether `flag` was given on the command line (even with its default value). After ParseFlags.
bool GivenOnCommandLine(const absl::CommandLineFlag& flag);

// The value of the numeric `flag`, which must be >= `min`; otherwise FlagError
// "--NAME needs an integer >= MIN, got 'VALUE'" ("a number" for floating-point flags).
template <typename T>
T GetFlagAtLeast(const absl::Flag<T>& flag, T min) {
  static_assert(std::is_arithmetic_v<T> && !std::is_same_v<T, bool>, "numeric flags only");
  const T value = absl::GetFlag(flag);
  if (!(value >= min)) {
    const absl::CommandLineFlag& handle = absl::GetFlagReflectionHandle(flag);
    FlagError(absl::StrCat("--", handle.Name(), " needs ", std::is_integral_v<T> ? "an integer" : "a number",
                           " >= ", min, ", got '", handle.CurrentValue(), "'"));
  }
  return value;
}

}  // namespace stwam
