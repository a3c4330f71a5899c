// ChunkExecutor: replan schedule, prefetch, held-back history frames and aggregation, against a
// scripted chunk source.
#include "client/chunk_executor.h"

#include <gtest/gtest.h>

#include <atomic>
#include <cmath>
#include <map>
#include <optional>
#include <stdexcept>
#include <string>
#include <thread>
#include <tuple>
#include <vector>

namespace stwam::client {
namespace {

constexpr int kDim = 2;

// Action value of chunk `q` at index `i`, dimension `d`: recognisable in asserts.
float Value(int64_t q, int i, int d) { return static_cast<float>(q * 100 + i + d * 0.5); }

v1::ActionChunk MakeChunk(int64_t step, int horizon, int dim = kDim) {
  v1::ActionChunk c;
  c.set_step(step);
  c.set_horizon(horizon);
  c.set_action_dim(dim);
  for (int i = 0; i < horizon; ++i)
    for (int d = 0; d < dim; ++d) c.add_actions(Value(step, i, d));
  return c;
}

v1::Observation Obs(int64_t step) {
  v1::Observation o;
  o.set_step(step);
  return o;
}

// Records every call in order ("act 3", "push 4,5"); answers queries at once unless `manual`, in
// which case the test fulfils them through release().
class FakeSource : public ChunkSource {
 public:
  explicit FakeSource(int horizon, bool manual = false) : horizon_(horizon), manual_(manual) {}

  absl::Status PushFrames(const std::vector<v1::Observation>& frames) override {
    std::string s = "push ";
    for (size_t i = 0; i < frames.size(); ++i) {
      s += (i ? "," : "") + std::to_string(frames[i].step());
      pushed.push_back(frames[i].step());
    }
    log.push_back(s);
    return push_error;
  }
  std::future<absl::StatusOr<v1::ActionChunk>> ActAsync(const v1::Observation& o,
                                                        const v1::RealTimeChunking* rtc) override {
    log.push_back("act " + std::to_string(o.step()));
    acts.push_back(o.step());
    rtcs.push_back(rtc ? std::optional<v1::RealTimeChunking>(*rtc) : std::nullopt);
    if (latency_ms > 0) std::this_thread::sleep_for(std::chrono::milliseconds(latency_ms));
    std::promise<absl::StatusOr<v1::ActionChunk>> p;
    auto f = p.get_future();
    if (manual_) {
      waiting_[o.step()] = std::move(p);
    } else if (async_latency_ms > 0) {
      act_calls++;
      return std::async(std::launch::async, [c = MakeChunk(o.step(), horizon_, dim), ms = async_latency_ms] {
        std::this_thread::sleep_for(std::chrono::milliseconds(ms));
        return absl::StatusOr<v1::ActionChunk>(c);
      });
    } else {
      p.set_value(MakeChunk(o.step() + step_offset, horizon_, dim));
    }
    act_calls++;
    return f;
  }
  void release(int64_t step) {
    waiting_.at(step).set_value(MakeChunk(step, horizon_, dim));
    waiting_.erase(step);
  }

  std::vector<std::string> log;
  std::vector<int64_t> acts, pushed;
  std::vector<std::optional<v1::RealTimeChunking>> rtcs;  // What each query carried.
  int latency_ms = 0;                                     // Each query blocks this long.
  int async_latency_ms = 0;       // Each query's chunk arrives this long after the call returned.
  std::atomic<int> act_calls{0};  // Readable from a helper thread.
  absl::Status push_error;
  int64_t step_offset = 0;  // Makes the source answer the wrong step.
  int dim = kDim;

 private:
  int horizon_;
  bool manual_;
  std::map<int64_t, std::promise<absl::StatusOr<v1::ActionChunk>>> waiting_;
};

std::vector<float> MustStep(ChunkExecutor& ex, int64_t t) {
  auto a = ex.Step(Obs(t));
  EXPECT_TRUE(a.ok()) << a.status();
  return a.ok() ? *a : std::vector<float>(kDim, NAN);
}

TEST(ChunkExecutor, ReplansEveryNStepsAndPushesTheRest) {
  FakeSource src(8);
  ExecutorOptions o;
  o.replan_steps = 4;
  ChunkExecutor ex(&src, kDim, 8, /*default_replan_steps=*/10, o);
  for (int t = 0; t < 12; ++t) {
    const auto a = MustStep(ex, t);
    const int q = t / 4 * 4;
    EXPECT_EQ(a[0], Value(q, t - q, 0)) << "step " << t;
    EXPECT_EQ(a[1], Value(q, t - q, 1)) << "step " << t;
  }
  EXPECT_EQ(src.acts, (std::vector<int64_t>{0, 4, 8}));
  EXPECT_EQ(src.pushed, (std::vector<int64_t>{1, 2, 3, 5, 6, 7, 9, 10, 11}));
  EXPECT_EQ(ex.stats().queries, 3);
  EXPECT_EQ(ex.stats().chunks_executed, 3);
  EXPECT_EQ(ex.stats().frames_pushed, 9);
  EXPECT_EQ(ex.stats().steps, 12);
}

TEST(ChunkExecutor, DefaultReplanStepsComeFromTheServer) {
  FakeSource src(32);
  ChunkExecutor ex(&src, kDim, 32, /*default_replan_steps=*/10, ExecutorOptions{});
  EXPECT_EQ(ex.replan_steps(), 10);
  for (int t = 0; t < 21; ++t) MustStep(ex, t);
  EXPECT_EQ(src.acts, (std::vector<int64_t>{0, 10, 20}));
}

TEST(ChunkExecutor, NoHistoryPushWhenDisabled) {
  FakeSource src(8);
  ExecutorOptions o;
  o.replan_steps = 4;
  o.push_history = false;
  ChunkExecutor ex(&src, kDim, 8, 4, o);
  for (int t = 0; t < 8; ++t) MustStep(ex, t);
  EXPECT_TRUE(src.pushed.empty());
  EXPECT_EQ(ex.stats().frames_pushed, 0);
}

TEST(ChunkExecutor, PrefetchQueriesEarlyAndSkipsTheLead) {
  FakeSource src(8);
  ExecutorOptions o;
  o.replan_steps = 4;
  o.prefetch = true;
  o.prefetch_lead = 1;
  ChunkExecutor ex(&src, kDim, 8, 4, o);
  for (int t = 0; t < 13; ++t) {
    const auto a = MustStep(ex, t);
    // Chunk k >= 1 was queried at 4k - 1 and takes over at 4k.
    const int64_t q = t < 4 ? 0 : t / 4 * 4 - 1;
    EXPECT_EQ(a[0], Value(q, static_cast<int>(t - q), 0)) << "step " << t;
  }
  EXPECT_EQ(src.acts, (std::vector<int64_t>{0, 3, 7, 11}));
  // Every non-query step is pushed once, in order, and never before the query of an earlier step
  // it follows has been sent.
  EXPECT_EQ(src.pushed, (std::vector<int64_t>{1, 2, 4, 5, 6, 8, 9, 10, 12}));
  EXPECT_EQ(ex.stats().queries, 4);
  EXPECT_EQ(ex.stats().frames_pushed + ex.stats().queries, 13);
  EXPECT_EQ(ex.stats().late_prefetches, 0);  // The fake answers at once.
}

TEST(ChunkExecutor, FramesObservedDuringAPrefetchAreHeldBackUntilItsChunk) {
  FakeSource src(10, /*manual=*/true);
  ExecutorOptions o;
  o.replan_steps = 5;
  o.prefetch = true;
  o.prefetch_lead = 3;
  ChunkExecutor ex(&src, kDim, 10, 5, o);
  // Step 0 blocks on its query: answer it from another thread.
  std::thread t0([&] {
    while (src.act_calls.load() == 0) std::this_thread::yield();
    src.release(0);
  });
  MustStep(ex, 0);
  t0.join();
  MustStep(ex, 1);  // push 1
  MustStep(ex, 2);  // act 2 (prefetch for step 5)
  MustStep(ex, 3);  // held back
  MustStep(ex, 4);  // held back
  EXPECT_EQ(src.log, (std::vector<std::string>{"act 0", "push 1", "act 2"}));
  src.release(2);
  const auto a = MustStep(ex, 5);  // takes over, flushes 3,4, then pushes 5
  EXPECT_EQ(a[0], Value(2, 3, 0));
  EXPECT_EQ(src.log, (std::vector<std::string>{"act 0", "push 1", "act 2", "push 3,4", "push 5"}));
}

TEST(ChunkExecutor, LatePrefetchKeepsTheCurrentChunkWhenNotWaiting) {
  FakeSource src(8, /*manual=*/true);
  ExecutorOptions o;
  o.replan_steps = 4;
  o.prefetch = true;
  o.prefetch_lead = 2;
  o.wait_for_prefetch = false;
  ChunkExecutor ex(&src, kDim, 8, 4, o);
  std::thread t0([&] {
    while (src.act_calls.load() == 0) std::this_thread::yield();
    src.release(0);
  });
  MustStep(ex, 0);
  t0.join();
  for (int t = 1; t < 6; ++t) {
    const auto a = MustStep(ex, t);
    EXPECT_EQ(a[0], Value(0, t, 0)) << "step " << t << " still runs chunk 0";
  }
  EXPECT_EQ(ex.stats().late_prefetches, 1);
  src.release(2);
  const auto a = MustStep(ex, 6);
  EXPECT_EQ(a[0], Value(2, 4, 0));  // Switched as soon as it was there.
  EXPECT_EQ(ex.stats().chunks_executed, 2);
}

TEST(ChunkExecutor, AverageAggregationIsTheMeanOfCoveringChunks) {
  FakeSource src(4);
  ExecutorOptions o;
  o.replan_steps = 2;
  o.aggregation = Aggregation::kAverage;
  ChunkExecutor ex(&src, kDim, 4, 2, o);
  // Queries at 0, 2, 4: step 0,1 -> chunk 0; 2,3 -> chunks 0 and 2; 4,5 -> chunks 2 and 4.
  std::vector<float> expect;
  for (int t = 0; t < 6; ++t) {
    const auto a = MustStep(ex, t);
    double sum = 0;
    int n = 0;
    for (int q = 0; q <= t; q += 2) {
      if (t - q < 4) {
        sum += Value(q, t - q, 1);
        ++n;
      }
    }
    EXPECT_FLOAT_EQ(a[1], static_cast<float>(sum / n)) << "step " << t;
  }
  EXPECT_EQ(ex.stats().chunks_executed, 3);
}

TEST(ChunkExecutor, AverageDecayFavoursNewerPredictions) {
  FakeSource src(4);
  ExecutorOptions o;
  o.replan_steps = 2;
  o.aggregation = Aggregation::kAverage;
  o.average_decay = 0.5;
  ChunkExecutor ex(&src, kDim, 4, 2, o);
  MustStep(ex, 0);
  MustStep(ex, 1);
  const auto a = MustStep(ex, 3 - 1);  // t = 2: chunk 0 (age 2) and chunk 2 (age 0).
  const double w0 = std::exp(-0.5 * 2), w2 = 1.0;
  EXPECT_FLOAT_EQ(a[0], static_cast<float>((w0 * Value(0, 2, 0) + w2 * Value(2, 0, 0)) / (w0 + w2)));
}

TEST(ChunkExecutor, RejectsBadOptions) {
  FakeSource src(8);
  ExecutorOptions o;
  o.replan_steps = 9;
  EXPECT_THROW(ChunkExecutor(&src, kDim, 8, 4, o), std::invalid_argument);
  o.replan_steps = 4;
  o.prefetch = true;
  o.prefetch_lead = 4;  // Not < replan_steps.
  EXPECT_THROW(ChunkExecutor(&src, kDim, 8, 4, o), std::invalid_argument);
  o.replan_steps = 6;
  o.prefetch_lead = 3;  // 6 + 3 > 8.
  EXPECT_THROW(ChunkExecutor(&src, kDim, 8, 4, o), std::invalid_argument);
  o.prefetch_lead = 2;
  EXPECT_NO_THROW(ChunkExecutor(&src, kDim, 8, 4, o));
  o.rtc = true;
  o.aggregation = Aggregation::kAverage;  // RTC continues one chunk; averaging would blend it away.
  EXPECT_THROW(ChunkExecutor(&src, kDim, 8, 4, o), std::invalid_argument);
  o.aggregation = Aggregation::kLatest;
  o.prefetch = false;
  EXPECT_THROW(ChunkExecutor(&src, kDim, 8, 4, o), std::invalid_argument);
  o.rtc = false;
  o.track_delay = true;  // Needs prefetch.
  EXPECT_THROW(ChunkExecutor(&src, kDim, 8, 4, o), std::invalid_argument);
  o.prefetch = true;
  o.control_hz = 0;
  EXPECT_THROW(ChunkExecutor(&src, kDim, 8, 4, o), std::invalid_argument);
}

// Each prefetched query carries the executing chunk from its own step on, d = the lead and s = N;
// the new chunk takes over at d, where its own action d is executed.
TEST(ChunkExecutor, RtcQueriesCarryTheExecutingChunkFromTheirStep) {
  FakeSource src(16);
  ExecutorOptions o;
  o.replan_steps = 8;
  o.prefetch = true;
  o.prefetch_lead = 3;
  o.rtc = true;
  ChunkExecutor ex(&src, kDim, 16, 8, o);
  for (int t = 0; t < 17; ++t) {
    const auto a = MustStep(ex, t);
    const int64_t q = t < 8 ? 0 : t < 16 ? 5 : 13;
    EXPECT_EQ(a[1], Value(q, static_cast<int>(t - q), 1)) << "step " << t;
  }
  ASSERT_EQ(src.acts, (std::vector<int64_t>{0, 5, 13}));
  EXPECT_FALSE(src.rtcs[0].has_value());  // The first query has nothing executing.
  for (const auto& [k, executing, from] : {std::tuple{1, 0, 5}, std::tuple{2, 5, 13}}) {
    ASSERT_TRUE(src.rtcs[k].has_value());
    const v1::RealTimeChunking& rtc = *src.rtcs[k];
    EXPECT_EQ(rtc.delay(), 3);
    EXPECT_EQ(rtc.execution_horizon(), 8);
    const int steps = 16 - (from - executing);
    ASSERT_EQ(rtc.prefix_steps(), steps);
    ASSERT_EQ(rtc.prefix_size(), steps * kDim);
    for (int i = 0; i < steps; ++i) {
      for (int d = 0; d < kDim; ++d) EXPECT_EQ(rtc.prefix(i * kDim + d), Value(executing, from - executing + i, d));
    }
  }
  EXPECT_EQ(ex.stats().last_lead, 3);
  EXPECT_EQ(ex.stats().prefetches, 2);  // The first query blocks; the two after it are prefetched.
  EXPECT_DOUBLE_EQ(ex.stats().MeanLead(), 3.0);
}

// The lead follows the slowest recent round trip in control steps, within 1 <= lead <= min(N - 1, H - N).
TEST(ChunkExecutor, TrackDelaySetsTheLeadFromObservedRoundTrips) {
  FakeSource src(32);
  src.latency_ms = 40;  // At 100 Hz: at least 4 control steps.
  ExecutorOptions o;
  o.replan_steps = 12;
  o.prefetch = true;
  o.prefetch_lead = 1;
  o.track_delay = true;
  o.control_hz = 100;
  ChunkExecutor ex(&src, kDim, 32, 12, o);
  for (int t = 0; t < 13; ++t) MustStep(ex, t);
  ASSERT_EQ(src.acts.size(), 2u);
  EXPECT_GE(ex.stats().last_lead, 4);
  EXPECT_LE(ex.stats().last_lead, 11);
  EXPECT_EQ(src.acts[1], 12 - ex.stats().last_lead);
  EXPECT_GE(ex.stats().wait_s, 0.04);  // The first, blocking query: the robot stood still.

  FakeSource slow(32);
  slow.latency_ms = 250;  // 25 steps at 100 Hz: clamped to N - 1 = 11.
  ChunkExecutor ex2(&slow, kDim, 32, 12, o);
  for (int t = 0; t < 13; ++t) MustStep(ex2, t);
  EXPECT_EQ(slow.acts, (std::vector<int64_t>{0, 1}));
  EXPECT_EQ(ex2.stats().last_lead, 11);
  EXPECT_EQ(ex2.stats().prefetches, 1);
  EXPECT_EQ(ex2.stats().lead_sum, 11);
}

// A late prefetch counts as standing still only for the part of its round trip that the steps executed
// meanwhile (lead 2 at control_hz) did not cover; a blocking query counts whole.
TEST(ChunkExecutor, StoodStillIsTheRoundTripBeyondTheStepsExecutedMeanwhile) {
  for (const double hz : {1.0, 1000.0}) {
    FakeSource src(16);
    src.async_latency_ms = 100;
    ExecutorOptions o;
    o.replan_steps = 8;
    o.prefetch = true;
    o.prefetch_lead = 2;
    o.control_hz = hz;
    ChunkExecutor ex(&src, kDim, 16, 8, o);
    MustStep(ex, 0);
    const double first = ex.stats().wait_s;
    EXPECT_GE(first, 0.1);
    for (int t = 1; t < 9; ++t) MustStep(ex, t);
    ASSERT_EQ(src.acts, (std::vector<int64_t>{0, 6}));
    if (hz == 1.0) {
      EXPECT_EQ(ex.stats().wait_s, first);  // 2 steps at 1 Hz cover the 0.1 s round trip.
    } else {
      EXPECT_GE(ex.stats().wait_s - first, 0.1 - 0.002);  // 2 ms covered of at least 100.
    }
  }
}

// Within a chunk the fake's actions are linear in the step (second difference 0); the switch from
// chunk 0 to chunk 8 jumps from 7 to 800 and shows in the two second differences that span it.
TEST(ChunkExecutor, JerkSeparatesChunkBoundariesFromChunkInteriors) {
  FakeSource src(16);
  ExecutorOptions o;
  o.replan_steps = 8;
  ChunkExecutor ex(&src, kDim, 16, 8, o);
  for (int t = 0; t < 16; ++t) MustStep(ex, t);
  const ExecutorStats& s = ex.stats();
  EXPECT_EQ(s.within_jerk_steps, 12);
  EXPECT_EQ(s.boundary_jerk_steps, 2);
  EXPECT_DOUBLE_EQ(s.WithinJerk(), 0.0);
  EXPECT_DOUBLE_EQ(s.BoundaryJerk(), 792.0);  // |800 - 2*7 + 6| and |801 - 2*800 + 7|, both dims.
  ex.Reset();
  ex.ResetStats();
  for (int t = 0; t < 3; ++t) MustStep(ex, t);
  EXPECT_EQ(ex.stats().within_jerk_steps, 1);  // A new episode starts without the old actions.
  EXPECT_EQ(ex.stats().boundary_jerk_steps, 0);
}

TEST(ChunkExecutor, StepsMustBeConsecutive) {
  FakeSource src(8);
  ChunkExecutor ex(&src, kDim, 8, 4, ExecutorOptions{});
  auto a = ex.Step(Obs(1));
  ASSERT_FALSE(a.ok());
  EXPECT_EQ(a.status().code(), absl::StatusCode::kInvalidArgument);
  MustStep(ex, 0);
  EXPECT_FALSE(ex.Step(Obs(0)).ok());
}

TEST(ChunkExecutor, RejectsChunksOfTheWrongShapeOrStep) {
  FakeSource src(8);
  src.step_offset = 1;
  ChunkExecutor ex(&src, kDim, 8, 4, ExecutorOptions{});
  auto a = ex.Step(Obs(0));
  ASSERT_FALSE(a.ok());
  EXPECT_EQ(a.status().code(), absl::StatusCode::kInternal);

  FakeSource src2(8);
  src2.dim = 3;
  ChunkExecutor ex2(&src2, kDim, 8, 4, ExecutorOptions{});
  EXPECT_EQ(ex2.Step(Obs(0)).status().code(), absl::StatusCode::kInternal);
}

TEST(ChunkExecutor, SourceErrorsPassThrough) {
  FakeSource src(8);
  src.push_error = absl::UnavailableError("gone");
  ChunkExecutor ex(&src, kDim, 8, 4, ExecutorOptions{});
  MustStep(ex, 0);
  EXPECT_EQ(ex.Step(Obs(1)).status().code(), absl::StatusCode::kUnavailable);
}

TEST(ChunkExecutor, ResetStartsANewEpisode) {
  FakeSource src(8);
  ExecutorOptions o;
  o.replan_steps = 4;
  ChunkExecutor ex(&src, kDim, 8, 4, o);
  for (int t = 0; t < 3; ++t) MustStep(ex, t);
  ex.Reset();
  const auto a = MustStep(ex, 0);
  EXPECT_EQ(a[0], Value(0, 0, 0));
  EXPECT_EQ(src.acts, (std::vector<int64_t>{0, 0}));
}

}  // namespace
}  // namespace stwam::client
