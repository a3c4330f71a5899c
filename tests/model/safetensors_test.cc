#include "model/io/safetensors.h"

#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>

#include "test_util.h"

namespace stwam {
namespace {

std::string ReadAll(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

void WriteAll(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
}

TEST(Safetensors, RoundTripKeepsValuesDtypesAndMetadata) {
  auto dir = testing::MakeTempDir("st");
  TensorMap in{{"a.weight", torch::randn({3, 4})},
               {"b", torch::arange(10, torch::kInt64)},
               {"mask", torch::tensor({true, false, true})},
               {"half", torch::randn({2, 2}).to(torch::kBFloat16)}};
  WriteSafetensors(dir + "/w.safetensors", in, {{"config", "{\"x\":1}"}});
  auto out = ReadSafetensors(dir + "/w.safetensors");
  ASSERT_EQ(out.tensors.size(), in.size());
  for (const auto& [name, t] : in) {
    ASSERT_TRUE(out.tensors.count(name)) << name;
    EXPECT_EQ(out.tensors[name].scalar_type(), t.scalar_type()) << name;
    EXPECT_TRUE(torch::equal(out.tensors[name], t)) << name;
  }
  EXPECT_EQ(out.metadata.at("config"), "{\"x\":1}");
  std::filesystem::remove_all(dir);
}

TEST(Safetensors, TruncatedFileIsAClearError) {
  auto dir = testing::MakeTempDir("st");
  WriteSafetensors(dir + "/w.safetensors", {{"w", torch::randn({64, 64})}});
  std::string bytes = ReadAll(dir + "/w.safetensors");
  WriteAll(dir + "/cut.safetensors", bytes.substr(0, bytes.size() - 100));
  try {
    ReadSafetensors(dir + "/cut.safetensors");
    FAIL() << "expected WeightError";
  } catch (const WeightError& e) {
    EXPECT_NE(std::string(e.what()).find("tensor 'w'"), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find("truncated"), std::string::npos) << e.what();
  }
  WriteAll(dir + "/tiny.safetensors", bytes.substr(0, 5));
  EXPECT_THROW(ReadSafetensors(dir + "/tiny.safetensors"), WeightError);
  std::filesystem::remove_all(dir);
}

TEST(Safetensors, CorruptHeaderIsAClearError) {
  std::string bytes(8, '\0');
  bytes[0] = 10;
  bytes += "{not json}";
  EXPECT_THROW(ParseSafetensors(bytes, "mem"), WeightError);
  std::string huge(8, '\xff');
  EXPECT_THROW(ParseSafetensors(huge + "{}", "mem"), WeightError);
  std::string header = R"({"w":{"dtype":"F32","shape":[4],"data_offsets":[0,8]}})";
  std::string wrong(8, '\0');
  wrong[0] = static_cast<char>(header.size());
  try {
    ParseSafetensors(wrong + header + std::string(8, '\0'), "mem");
    FAIL() << "expected WeightError";
  } catch (const WeightError& e) {
    EXPECT_NE(std::string(e.what()).find("need 16"), std::string::npos) << e.what();
  }
  std::string missing_dir = "/nonexistent/file.safetensors";
  EXPECT_THROW(ReadSafetensors(missing_dir), WeightError);
}

std::string WithHeader(const std::string& header) {
  std::string bytes(8, '\0');
  for (int i = 0; i < 8; ++i) bytes[i] = static_cast<char>((header.size() >> (8 * i)) & 0xff);
  return bytes + header;
}

// Found by tests/fuzz/safetensors_fuzz (regressions/safetensors/): dumping a deeply nested metadata value
// overflowed the stack.
TEST(Safetensors, DeeplyNestedMetadataIsAClearError) {
  const size_t depth = 100000;
  const std::string deep = std::string(depth, '[') + std::string(depth, ']');
  try {
    ParseSafetensors(WithHeader(R"({"__metadata__":{"ok":"1","deep":)" + deep + "}}"), "mem");
    FAIL() << "expected WeightError";
  } catch (const WeightError& e) {
    EXPECT_STREQ(e.what(), "mem: __metadata__ entry 'deep' is nested deeper than 64 levels");
  }
  // Shallow non-string values are still kept as their JSON text.
  const std::string ok = std::string(63, '[') + "1" + std::string(63, ']');
  EXPECT_EQ(ParseSafetensors(WithHeader(R"({"__metadata__":{"v":)" + ok + "}}"), "mem").metadata.at("v"), ok);
}

TEST(ParityFixtures, AllFixtureFilesParse) {
  STWAM_REQUIRE_PARITY();
  int files = 0;
  for (const auto& entry : std::filesystem::directory_iterator(testing::ParityDir())) {
    if (entry.path().extension() != ".safetensors") continue;
    auto f = ReadSafetensors(entry.path().string());
    EXPECT_FALSE(f.tensors.empty()) << entry.path();
    ++files;
  }
  EXPECT_GE(files, 1);
}

}  // namespace
}  // namespace stwam
