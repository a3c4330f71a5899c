#include "server/shared_cache.h"

#include <gtest/gtest.h>

#include <atomic>
#include <thread>

namespace stwam::server {
namespace {

TEST(SharedCache, SharesValuesAndEvictsLeastRecentlyUsed) {
  int made = 0;
  SharedCache<std::string> cache(2, [&](const std::string& k) -> absl::StatusOr<std::shared_ptr<const std::string>> {
    ++made;
    return std::make_shared<const std::string>("enc(" + k + ")");
  });
  auto a1 = *cache.Get("a");
  auto a2 = *cache.Get("a");
  EXPECT_EQ(a1, a2);  // Same object: shared across sessions.
  EXPECT_EQ(*a1, "enc(a)");
  EXPECT_EQ(made, 1);
  { auto b = *cache.Get("b"); }
  { auto c = *cache.Get("c"); }  // Evicts "a" from the LRU; a1 is still alive.
  EXPECT_EQ(cache.size(), 2u);
  auto a3 = *cache.Get("a");
  EXPECT_EQ(a3, a1);  // Found through the weak reference: not re-encoded.
  EXPECT_EQ(made, 3);
  a1.reset();
  a2.reset();
  a3.reset();
  { auto d = *cache.Get("d"); }
  { auto e = *cache.Get("e"); }  // "a" is gone from the LRU and no longer alive.
  cache.Get("a").IgnoreError();
  EXPECT_EQ(made, 6);
}

TEST(SharedCache, ErrorsAreReturnedNotCached) {
  int calls = 0;
  SharedCache<int> cache(4, [&](const std::string&) -> absl::StatusOr<std::shared_ptr<const int>> {
    if (++calls == 1) return absl::InvalidArgumentError("bad text");
    return std::make_shared<const int>(7);
  });
  EXPECT_EQ(cache.Get("x").status().code(), absl::StatusCode::kInvalidArgument);
  auto ok = cache.Get("x");
  ASSERT_TRUE(ok.ok());
  EXPECT_EQ(**ok, 7);
}

TEST(SharedCache, ConcurrentMissesAgreeOnOneValue) {
  std::atomic<int> made{0};
  SharedCache<int> cache(8, [&](const std::string&) -> absl::StatusOr<std::shared_ptr<const int>> {
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
    return std::make_shared<const int>(++made);
  });
  std::vector<std::shared_ptr<const int>> got(8);
  std::vector<std::thread> threads;
  for (int i = 0; i < 8; ++i) threads.emplace_back([&, i] { got[i] = *cache.Get("same"); });
  for (auto& t : threads) t.join();
  for (const auto& g : got) EXPECT_EQ(g, got[0]);
}

}  // namespace
}  // namespace stwam::server
