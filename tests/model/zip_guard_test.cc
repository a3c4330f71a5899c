#include "model/io/zip_guard.h"

#include <caffe2/serialize/inline_container.h>
#include <caffe2/serialize/istream_adapter.h>
#include <gtest/gtest.h>

#include <sstream>
#include <string>

#include "model/io/tensor_map.h"
#include "test_util.h"

namespace stwam {
namespace {

// A PyTorchStreamWriter archive of data.pkl (10 bytes) and data/0 (100 bytes), both stored.
std::string SmallArchive() {
  std::string out;
  caffe2::serialize::PyTorchStreamWriter writer([&out](const void* data, size_t n) {
    out.append(static_cast<const char*>(data), n);
    return n;
  });
  const std::string pickle(10, 'p'), storage(100, 's');
  writer.writeRecord("data.pkl", pickle.data(), pickle.size());
  writer.writeRecord("data/0", storage.data(), storage.size());
  writer.writeEndOfFile();
  return out;
}

using testing::CentralHeader;
using testing::GetLE;
using testing::PutLE;

// The zip guard's message for `zip`, or "" when it accepts it.
std::string GuardError(const std::string& zip) {
  std::istringstream stream(zip);
  caffe2::serialize::IStreamAdapter in(&stream);
  try {
    CheckClaimedRecordSizes(in, "z.pt");
  } catch (const WeightError& e) {
    return e.what();
  }
  return "";
}

TEST(ZipGuardTest, AcceptsHonestArchivesAndLeavesUnreadableOnesToMiniz) {
  EXPECT_EQ(GuardError(SmallArchive()), "");
  EXPECT_EQ(GuardError(""), "");
  EXPECT_EQ(GuardError("not a zip archive at all, but long enough to hold a directory record"), "");
}

TEST(ZipGuardTest, RefusesAStoredRecordClaimingMoreThanItStores) {
  const std::string zip = SmallArchive();
  std::string bad = zip;
  PutLE(&bad, CentralHeader(bad, "archive/data/0") + 24, 101, 4);
  EXPECT_EQ(GuardError(bad), "z.pt: zip record 'archive/data/0' claims 101 bytes from 100 stored bytes in a " +
                                 std::to_string(zip.size()) + "-byte archive (corrupt archive or zip bomb)");
  // With a directory miniz cannot parse (the first header's signature broken) the guard leaves it to miniz.
  PutLE(&bad, CentralHeader(zip, "archive/data.pkl"), 0, 4);
  EXPECT_EQ(GuardError(bad), "");
}

TEST(ZipGuardTest, BoundsADeflatedRecordByDeflatesLargestExpansion) {
  const std::string zip = SmallArchive();
  const size_t h = CentralHeader(zip, "archive/data/0");
  std::string deflated = zip;
  PutLE(&deflated, h + 10, 8, 2);                  // Method: deflate.
  PutLE(&deflated, h + 24, 100 * 1032 + 1024, 4);  // The most 100 deflated bytes can expand to.
  EXPECT_EQ(GuardError(deflated), "");
  PutLE(&deflated, h + 24, 100 * 1032 + 1025, 4);
  EXPECT_EQ(GuardError(deflated),
            "z.pt: zip record 'archive/data/0' claims 104225 bytes from 100 compressed bytes "
            "in a " +
                std::to_string(zip.size()) + "-byte archive (corrupt archive or zip bomb)");
}

}  // namespace
}  // namespace stwam
