#include "model/io/checkpoint_internal.h"

#include <gtest/gtest.h>

#include <string>

namespace stwam {
namespace {

TEST(CheckpointInternalTest, StorageTypesMapNamesAndDtypesBothWays) {
  const StorageType* by_name = FindStorageType("BFloat16Storage");
  ASSERT_NE(by_name, nullptr);
  EXPECT_EQ(by_name->dtype, torch::kBFloat16);
  const StorageType* by_dtype = FindStorageType(torch::kInt64);
  ASSERT_NE(by_dtype, nullptr);
  EXPECT_STREQ(by_dtype->name, "LongStorage");
  EXPECT_EQ(FindStorageType("floatStorage"), nullptr);  // Names are case-sensitive, as in Python.
  EXPECT_EQ(FindStorageType("UntypedStorage"), nullptr);
  EXPECT_EQ(FindStorageType(torch::kQInt8), nullptr);
}

TEST(CheckpointInternalTest, Utf8CheckIsStrict) {
  EXPECT_TRUE(IsValidUtf8(""));
  EXPECT_TRUE(IsValidUtf8("mot.blocks.0"));
  EXPECT_TRUE(IsValidUtf8("\xc3\xa9\xe2\x82\xac\xf0\x9f\x98\x80"));  // U+00E9, U+20AC, U+1F600.
  EXPECT_FALSE(IsValidUtf8("\xc0\xaf"));                             // Overlong '/'.
  EXPECT_FALSE(IsValidUtf8("\xe0\x80\xaf"));                         // Overlong, three bytes.
  EXPECT_FALSE(IsValidUtf8("\xed\xa0\x80"));                         // Surrogate U+D800.
  EXPECT_FALSE(IsValidUtf8("\xf4\x90\x80\x80"));                     // Above U+10FFFF.
  EXPECT_FALSE(IsValidUtf8("\xe2\x82"));                             // Truncated sequence.
  EXPECT_FALSE(IsValidUtf8("a\x80"));                                // Lone continuation byte.
}

TEST(CheckpointInternalTest, PrintableEscapesAndCuts) {
  EXPECT_EQ(Printable("data/0"), "data/0");
  EXPECT_EQ(Printable(std::string("a\0b\n\xff", 5)), "a\\x00b\\x0a\\xff");
  EXPECT_EQ(Printable("abcdef", 3), "abc...");
  EXPECT_EQ(Printable(std::string(80, 'x')), std::string(80, 'x'));
  EXPECT_EQ(Printable(std::string(81, 'x')), std::string(80, 'x') + "...");
}

TEST(CheckpointInternalTest, FirstLineDropsTheRest) {
  EXPECT_EQ(FirstLine("PytorchStreamReader failed\nException raised from ..."), "PytorchStreamReader failed");
  EXPECT_EQ(FirstLine("one line"), "one line");
  EXPECT_EQ(FirstLine("\nsecond"), "");
}

}  // namespace
}  // namespace stwam
