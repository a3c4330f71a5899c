#include "common/flags.h"

#include <atomic>
#include <cstdio>
#include <cstdlib>
#include <iostream>
#include <string>
#include <vector>

#include "absl/flags/internal/parse.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "absl/flags/usage_config.h"
#include "absl/strings/match.h"
#include "absl/strings/strip.h"

namespace stwam {

namespace {

// The status the process ends with if absl::ParseCommandLine exits; -1 outside it. Abseil exits 1
// both after printing help and for a bad command line; the stwam binaries exit 0 and 2 (for
// stwam-health, 1 means NOT_SERVING).
std::atomic<int> g_parse_exit_status{-1};

// argv[0] without its directory, for messages.
std::string& ProgramName() {
  static std::string name = "stwam";
  return name;
}

void ExitWithParseStatus() {
  const int status = g_parse_exit_status.load();
  if (status < 0) return;
  std::cout.flush();
  std::cerr.flush();
  std::fflush(nullptr);
  std::_Exit(status);
}

// Whether argv asks for help, the version or only a check of the arguments: abseil's usage flags.
bool AsksForUsage(int argc, char** argv) {
  for (int i = 1; i < argc; ++i) {
    absl::string_view arg = argv[i];
    if (arg == "--") break;
    if (!absl::ConsumePrefix(&arg, "--") && !absl::ConsumePrefix(&arg, "-")) continue;
    const absl::string_view name = arg.substr(0, arg.find('='));
    for (absl::string_view usage_flag :
         {"help", "helpfull", "helpshort", "helppackage", "helpon", "helpmatch", "version", "only_check_args"}) {
      if (name == usage_flag) return true;
    }
  }
  return false;
}

// Source file names as the repository names them: __FILE__ may be absolute (under STWAM_SOURCE_DIR)
// or, with CCACHE_BASEDIR, relative to the build folder.
std::string RepositoryPath(absl::string_view file) {
  absl::ConsumePrefix(&file, STWAM_SOURCE_DIR "/");
  while (absl::ConsumePrefix(&file, "../") || absl::ConsumePrefix(&file, "./")) {
  }
  return std::string(file);
}

// The binary's own flags: every file but abseil's (--flagfile, --fromenv, ...; under --helpfull).
bool IsOwnFlagFile(absl::string_view file) { return !absl::StartsWith(file, "absl/"); }

}  // namespace

void ParseFlags(int argc, char** argv, absl::string_view usage) {
  if (argc > 0) {
    const absl::string_view invoked = argv[0];
    ProgramName() = std::string(invoked.substr(invoked.rfind('/') + 1));
  }
  absl::FlagsUsageConfig config;
  config.contains_help_flags = IsOwnFlagFile;
  config.contains_helpshort_flags = IsOwnFlagFile;
  config.contains_helppackage_flags = IsOwnFlagFile;
  config.version_string = [] { return absl::StrCat(ProgramName(), " ", STWAM_VERSION, "\n"); };
  config.normalize_filename = RepositoryPath;
  absl::SetFlagsUsageConfig(config);
  // Abseil aborts on a second SetProgramUsageMessage; later calls (tests) keep the first message.
  static const bool usage_set = (absl::SetProgramUsageMessage(usage), true);
  (void)usage_set;

  g_parse_exit_status = AsksForUsage(argc, argv) ? 0 : 2;
  static const bool registered = std::atexit(ExitWithParseStatus) == 0;
  (void)registered;
  const std::vector<char*> rest = absl::ParseCommandLine(argc, argv);
  g_parse_exit_status = -1;
  if (rest.size() > 1) FlagError(absl::StrCat("unexpected argument '", rest[1], "' (flags are --name=value)"));
}

void FlagError(absl::string_view message) {
  std::fprintf(stderr, "%s: %.*s\n", ProgramName().c_str(), static_cast<int>(message.size()), message.data());
  std::exit(2);
}

bool GivenOnCommandLine(const absl::CommandLineFlag& flag) {
  // CommandLineFlag::IsSpecifiedOnCommandLine is private in abseil 20220623; this is its public
  // counterpart for flags parsed by absl::ParseCommandLine.
  return absl::flags_internal::WasPresentOnCommandLine(flag.Name());
}

}  // namespace stwam
