#include "common/flags.h"

#include <gtest/gtest.h>

#include <cstdint>
#include <string>
#include <vector>

#include "absl/flags/flag.h"

ABSL_FLAG(int, flags_test_count, 3, "a count (>= 1)");
ABSL_FLAG(double, flags_test_rate, 0.5, "a rate (>= 0)");
ABSL_FLAG(std::string, flags_test_name, "none", "a name");
ABSL_FLAG(bool, flags_test_switch, false, "a switch");

namespace stwam {
namespace {

// Runs ParseFlags on "flags_test" + `args`.
void Parse(std::vector<std::string> args) {
  args.insert(args.begin(), "flags_test");
  std::vector<char*> argv;
  for (std::string& a : args) argv.push_back(a.data());
  argv.push_back(nullptr);
  ParseFlags(static_cast<int>(args.size()), argv.data(), "checks of common/flags.h");
}

TEST(ParseFlags, TakesBothValueFormsAndRecordsWhatWasGiven) {
  Parse({"--flags_test_count", "7", "--flags_test_name=seven", "--flags_test_switch"});
  EXPECT_EQ(absl::GetFlag(FLAGS_flags_test_count), 7);
  EXPECT_EQ(absl::GetFlag(FLAGS_flags_test_name), "seven");
  EXPECT_TRUE(absl::GetFlag(FLAGS_flags_test_switch));
  EXPECT_TRUE(GivenOnCommandLine(absl::GetFlagReflectionHandle(FLAGS_flags_test_count)));
  EXPECT_FALSE(GivenOnCommandLine(absl::GetFlagReflectionHandle(FLAGS_flags_test_rate)));
}

TEST(ParseFlags, BadCommandLinesExit2) {
  EXPECT_EXIT(Parse({"--flags_test_unknown=1"}), ::testing::ExitedWithCode(2), "Unknown command line flag");
  EXPECT_EXIT(Parse({"--flags_test_count=many"}), ::testing::ExitedWithCode(2), "Illegal value 'many'");
  EXPECT_EXIT(Parse({"--flags_test_switch", "true"}), ::testing::ExitedWithCode(2),
              "flags_test: unexpected argument 'true'");
}

TEST(ParseFlags, HelpAndVersionExit0) {
  EXPECT_EXIT(Parse({"--help"}), ::testing::ExitedWithCode(0), "");
  EXPECT_EXIT(Parse({"--helpshort"}), ::testing::ExitedWithCode(0), "");
  EXPECT_EXIT(Parse({"--version"}), ::testing::ExitedWithCode(0), "");
}

TEST(GetFlagAtLeast, ReturnsTheValueOrNamesTheFlagAndTheLimit) {
  absl::SetFlag(&FLAGS_flags_test_count, 1);
  EXPECT_EQ(GetFlagAtLeast(FLAGS_flags_test_count, 1), 1);
  absl::SetFlag(&FLAGS_flags_test_count, 0);
  EXPECT_EXIT(GetFlagAtLeast(FLAGS_flags_test_count, 1), ::testing::ExitedWithCode(2),
              "--flags_test_count needs an integer >= 1, got '0'");
  absl::SetFlag(&FLAGS_flags_test_rate, -0.25);
  EXPECT_EXIT(GetFlagAtLeast(FLAGS_flags_test_rate, 0.0), ::testing::ExitedWithCode(2),
              "--flags_test_rate needs a number >= 0, got '-0.25'");
  absl::SetFlag(&FLAGS_flags_test_rate, 0.0);
  EXPECT_EQ(GetFlagAtLeast(FLAGS_flags_test_rate, 0.0), 0.0);
}

}  // namespace
}  // namespace stwam
