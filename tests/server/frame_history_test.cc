#include "server/frame_history.h"

#include <gtest/gtest.h>

#include <thread>

namespace stwam::server {
namespace {

std::shared_ptr<FrameSlot> Ready(int64_t step) {
  auto s = std::make_shared<FrameSlot>(step);
  s->SetReady(std::make_shared<Latent>(Latent{static_cast<float>(step)}));
  return s;
}

// Steps chosen for each offset; -1 stands for "the current frame".
std::vector<int64_t> Steps(const std::vector<std::shared_ptr<FrameSlot>>& slots) {
  std::vector<int64_t> out;
  for (const auto& s : slots) out.push_back(s ? s->step() : -1);
  return out;
}

const std::vector<int> kOffsets{-24, -16, -8, -1};

TEST(FrameHistory, FirstQueryOfEpisodeUsesCurrentFrameEverywhere) {
  FrameHistory h(kOffsets);
  EXPECT_EQ(Steps(h.Select(0)), (std::vector<int64_t>{-1, -1, -1, -1}));
  EXPECT_EQ(Steps(h.Select(7)), (std::vector<int64_t>{-1, -1, -1, -1}));
}

TEST(FrameHistory, ClampsToFirstFrameOfEpisode) {
  FrameHistory h(kOffsets);
  for (int s = 0; s < 10; ++s) ASSERT_TRUE(h.Add(Ready(s)).ok());
  // Query at 10: targets -14, -6, 2, 9 -> clamp to first (0).
  EXPECT_EQ(Steps(h.Select(10)), (std::vector<int64_t>{0, 0, 2, 9}));
}

TEST(FrameHistory, FullHistoryReadsExactOffsets) {
  FrameHistory h(kOffsets);
  for (int s = 0; s < 40; ++s) ASSERT_TRUE(h.Add(Ready(s)).ok());
  EXPECT_EQ(Steps(h.Select(40)), (std::vector<int64_t>{16, 24, 32, 39}));
  // Pruned to what later queries can reach: steps >= 39 - 24 = 15.
  EXPECT_EQ(h.size(), 25u);
  EXPECT_EQ(h.first_step(), 0);
}

TEST(FrameHistory, GapsUseNearestEarlierFrame) {
  FrameHistory h(kOffsets);
  for (int s : {0, 10, 20, 30}) ASSERT_TRUE(h.Add(Ready(s)).ok());
  // Query at 40: targets 16, 24, 32, 39 -> nearest earlier 10, 20, 30, 30.
  EXPECT_EQ(Steps(h.Select(40)), (std::vector<int64_t>{10, 20, 30, 30}));
  // Bound after step 30 is 6: frame 0 still serves targets in [0, 10).
  EXPECT_EQ(h.size(), 4u);
  ASSERT_TRUE(h.Add(Ready(50)).ok());
  // Bound 26: frame 20 serves targets in [20, 26); 0 and 10 are unreachable.
  EXPECT_EQ(h.size(), 3u);
  EXPECT_EQ(Steps(h.Select(50)), (std::vector<int64_t>{20, 30, 30, 30}));
}

TEST(FrameHistory, BackwardsStepIsFailedPrecondition) {
  FrameHistory h(kOffsets);
  ASSERT_TRUE(h.Add(Ready(5)).ok());
  absl::Status st = h.CheckStep(4);
  EXPECT_EQ(st.code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_NE(st.message().find("step 4 is before the session's latest step 5"), std::string::npos) << st;
  EXPECT_EQ(h.Add(Ready(3)).code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_EQ(h.CheckStep(-1).code(), absl::StatusCode::kInvalidArgument);
}

TEST(FrameHistory, DuplicateStepReplaces) {
  FrameHistory h(kOffsets);
  ASSERT_TRUE(h.Add(Ready(0)).ok());
  auto a = Ready(1), b = Ready(1);
  ASSERT_TRUE(h.Add(a).ok());
  ASSERT_TRUE(h.Add(b).ok());
  EXPECT_EQ(h.size(), 2u);
  auto sel = h.Select(2);
  EXPECT_EQ(sel[3], b);
}

TEST(FrameHistory, FailedFramesAreSkipped) {
  FrameHistory h(kOffsets);
  ASSERT_TRUE(h.Add(Ready(0)).ok());
  auto bad = std::make_shared<FrameSlot>(1);
  ASSERT_TRUE(h.Add(bad).ok());
  bad->SetFailed();
  EXPECT_EQ(Steps(h.Select(2)), (std::vector<int64_t>{0, 0, 0, 0}));
}

TEST(FrameHistory, ClearStartsNewEpisode) {
  FrameHistory h(kOffsets);
  for (int s = 0; s < 30; ++s) ASSERT_TRUE(h.Add(Ready(s)).ok());
  h.Clear();
  EXPECT_EQ(h.size(), 0u);
  EXPECT_TRUE(h.CheckStep(0).ok());
  ASSERT_TRUE(h.Add(Ready(3)).ok());
  EXPECT_EQ(Steps(h.Select(5)), (std::vector<int64_t>{3, 3, 3, 3}));
}

TEST(FrameSlot, FirstOutcomeWinsAndWakesWaiters) {
  FrameSlot slot(3);
  std::shared_ptr<const Latent> got;
  std::thread waiter([&] { got = slot.Wait(); });
  slot.SetReady(std::make_shared<Latent>(Latent{1.5f, 2.5f}));
  slot.SetFailed();
  waiter.join();
  ASSERT_TRUE(got);
  EXPECT_EQ(*got, (Latent{1.5f, 2.5f}));
  EXPECT_TRUE(slot.ready());
  EXPECT_FALSE(slot.failed());
  FrameSlot failed(4);
  failed.SetFailed();
  EXPECT_EQ(failed.Wait(), nullptr);
}

}  // namespace
}  // namespace stwam::server
