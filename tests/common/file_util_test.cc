#include "common/file_util.h"

#include <gtest/gtest.h>
#include <unistd.h>

#include <cstdio>
#include <fstream>
#include <string>

namespace stwam {
namespace {

std::string TempPath(const std::string& name) {
  return ::testing::TempDir() + "/file_util_test_" + std::to_string(getpid()) + "_" + name;
}

TEST(ReadFile, ReadsEveryByte) {
  const std::string path = TempPath("bytes");
  const std::string bytes("a\0b\r\n\xff", 6);
  std::ofstream(path, std::ios::binary) << bytes;
  std::string out = "old";
  ASSERT_TRUE(ReadFile(path, &out));
  EXPECT_EQ(out, bytes);
  std::ofstream(path, std::ios::binary | std::ios::trunc).flush();
  ASSERT_TRUE(ReadFile(path, &out));
  EXPECT_EQ(out, "");
  std::remove(path.c_str());
}

TEST(ReadFile, MissingFileIsFalseAndLeavesTheOutput) {
  std::string out = "kept";
  EXPECT_FALSE(ReadFile(TempPath("missing"), &out));
  EXPECT_EQ(out, "kept");
}

}  // namespace
}  // namespace stwam
