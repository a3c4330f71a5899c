#include "server/dynamic_batcher.h"

#include <gtest/gtest.h>

#include <future>

#include "server/fake_backend.h"

namespace stwam::server {
namespace {

using testing::FakeBackend;

struct Pending {
  std::shared_ptr<std::promise<absl::StatusOr<QueryResult>>> promise =
      std::make_shared<std::promise<absl::StatusOr<QueryResult>>>();
  std::future<absl::StatusOr<QueryResult>> future = promise->get_future();
};

// A query whose state[0] is `id` (FakeBackend echoes it into the actions and its order log).
std::unique_ptr<QueryRequest> Query(float id, Pending* p, float pixel = 0) {
  auto q = std::make_unique<QueryRequest>();
  q->image.assign(3 * 64 * 96, pixel);
  q->state.assign(8, 0);
  q->state[0] = id;
  q->history.assign(4, nullptr);
  auto promise = p->promise;
  q->on_done = [promise](absl::StatusOr<QueryResult> r) { promise->set_value(std::move(r)); };
  return q;
}

BatchingOptions Opts(int max_batch, int delay_ms = 2) {
  BatchingOptions o;
  o.max_batch_size = max_batch;
  o.max_queue_delay = std::chrono::milliseconds(delay_ms);
  return o;
}

TEST(DynamicBatcher, BatchesQueuedQueriesUpToMaxBatchSize) {
  FakeBackend w;
  DynamicBatcher b({&w}, Opts(4));
  w.BlockNext();
  Pending first;
  ASSERT_TRUE(b.Enqueue(Query(1, &first)).ok());
  w.WaitUntilBlocked();
  std::vector<Pending> rest(5);
  for (int i = 0; i < 5; ++i) ASSERT_TRUE(b.Enqueue(Query(10 + i, &rest[i])).ok());
  EXPECT_EQ(b.queue_depth(), 5u);
  w.Release();
  ASSERT_TRUE(first.future.get().ok());
  for (int i = 0; i < 5; ++i) {
    auto r = rest[i].future.get();
    ASSERT_TRUE(r.ok()) << r.status();
    ASSERT_EQ(r->actions.size(), 32u * 7);
    EXPECT_EQ(r->actions[0], 10 + i);  // Each query gets its own answer.
  }
  EXPECT_EQ(w.batch_sizes(), (std::vector<int>{1, 4, 1}));
}

TEST(DynamicBatcher, LoneQueryRunsAfterMaxQueueDelay) {
  FakeBackend w;
  DynamicBatcher b({&w}, Opts(8, 1));
  Pending p;
  ASSERT_TRUE(b.Enqueue(Query(5, &p)).ok());
  auto r = p.future.get();
  ASSERT_TRUE(r.ok());
  EXPECT_EQ(r->batch_size, 1);
  EXPECT_GE(r->queue_ms, 0.0);
}

TEST(DynamicBatcher, EarliestDeadlineFirst) {
  FakeBackend w;
  DynamicBatcher b({&w}, Opts(1));
  w.BlockNext();
  Pending blocker;
  ASSERT_TRUE(b.Enqueue(Query(0, &blocker)).ok());
  w.WaitUntilBlocked();
  const auto now = Clock::now();
  std::vector<Pending> p(4);
  auto none = Query(4, &p[0]);  // No deadline: due 30 s after arrival.
  auto far = Query(3, &p[1]);
  far->deadline = now + std::chrono::seconds(20);
  auto mid = Query(2, &p[2]);
  mid->deadline = now + std::chrono::seconds(10);
  auto near = Query(1, &p[3]);
  near->deadline = now + std::chrono::seconds(5);
  for (auto* q : {&none, &far, &mid, &near}) ASSERT_TRUE(b.Enqueue(std::move(*q)).ok());
  w.Release();
  for (auto& x : p) ASSERT_TRUE(x.future.get().ok());
  EXPECT_EQ(w.order(), (std::vector<float>{0, 1, 2, 3, 4}));
}

TEST(DynamicBatcher, CancelledAndExpiredQueriesNeverReachTheModel) {
  FakeBackend w;
  DynamicBatcher b({&w}, Opts(4));
  w.BlockNext();
  Pending blocker, cancelled, expired, ok;
  ASSERT_TRUE(b.Enqueue(Query(0, &blocker)).ok());
  w.WaitUntilBlocked();
  auto c = Query(1, &cancelled);
  c->is_cancelled = [] { return true; };
  c->current = std::make_shared<FrameSlot>(0);
  auto slot = c->current;
  auto e = Query(2, &expired);
  e->deadline = Clock::now() - std::chrono::milliseconds(1);
  ASSERT_TRUE(b.Enqueue(std::move(c)).ok());
  ASSERT_TRUE(b.Enqueue(std::move(e)).ok());
  ASSERT_TRUE(b.Enqueue(Query(3, &ok)).ok());
  w.Release();
  EXPECT_EQ(cancelled.future.get().status().code(), absl::StatusCode::kCancelled);
  EXPECT_EQ(expired.future.get().status().code(), absl::StatusCode::kDeadlineExceeded);
  EXPECT_TRUE(ok.future.get().ok());
  EXPECT_TRUE(slot->failed());  // The dropped query's frame will not be used as history.
  EXPECT_EQ(w.order(), (std::vector<float>{0, 3}));
}

TEST(DynamicBatcher, HistoryFramesAreEncodedBeforeQueries) {
  FakeBackend w;
  DynamicBatcher b({&w}, Opts(4));
  w.BlockNext();
  Pending blocker, q;
  ASSERT_TRUE(b.Enqueue(Query(0, &blocker)).ok());
  w.WaitUntilBlocked();
  // The frame is queued after nothing else, the query reads it: the frame must run first.
  auto slot = std::make_shared<FrameSlot>(7);
  std::vector<FrameRequest> frames(1);
  frames[0].image.assign(3 * 64 * 96, 0.25f);
  frames[0].slot = slot;
  auto query = Query(1, &q, 0.5f);
  query->history = {slot, slot, nullptr, slot};
  query->step = 9;
  ASSERT_TRUE(b.Enqueue(std::move(query)).ok());
  ASSERT_TRUE(b.EnqueueFrames(std::move(frames)).ok());
  w.Release();
  auto r = q.future.get();
  ASSERT_TRUE(r.ok());
  // 1 + 1000 * (3 * 0.25 + 0.5): history latents were the frame's.
  EXPECT_FLOAT_EQ(r->actions[0], 1 + 1000 * 1.25f);
  EXPECT_EQ(r->history_steps, (std::vector<int64_t>{7, 7, 9, 7}));
  EXPECT_EQ(w.events(), (std::vector<std::string>{"act:1", "frames:1", "act:1"}));
}

TEST(DynamicBatcher, CurrentFrameLatentIsKept) {
  FakeBackend w;
  DynamicBatcher b({&w}, Opts(2));
  Pending p;
  auto q = Query(1, &p, 0.75f);
  q->current = std::make_shared<FrameSlot>(3);
  auto slot = q->current;
  ASSERT_TRUE(b.Enqueue(std::move(q)).ok());
  ASSERT_TRUE(p.future.get().ok());
  auto latent = slot->Wait();
  ASSERT_TRUE(latent);
  EXPECT_EQ(*latent, (Latent{0.75f}));
}

TEST(DynamicBatcher, BadQueryDoesNotFailItsBatchMates) {
  FakeBackend w;
  DynamicBatcher b({&w}, Opts(4));
  w.BlockNext();
  Pending blocker;
  ASSERT_TRUE(b.Enqueue(Query(0, &blocker)).ok());
  w.WaitUntilBlocked();
  std::vector<Pending> p(3);
  ASSERT_TRUE(b.Enqueue(Query(1, &p[0])).ok());
  ASSERT_TRUE(b.Enqueue(Query(666, &p[1])).ok());
  ASSERT_TRUE(b.Enqueue(Query(2, &p[2])).ok());
  w.Release();
  EXPECT_TRUE(p[0].future.get().ok());
  auto bad = p[1].future.get();
  EXPECT_EQ(bad.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(bad.status().message().find("poison"), std::string::npos);
  EXPECT_TRUE(p[2].future.get().ok());
}

TEST(DynamicBatcher, StopRunsQueuedWorkThenRefuses) {
  FakeBackend w;
  DynamicBatcher b({&w}, Opts(2, 1000));  // Long delay: only Stop dispatches the partial batch.
  Pending p;
  ASSERT_TRUE(b.Enqueue(Query(1, &p)).ok());
  b.Stop();
  EXPECT_TRUE(p.future.get().ok());
  Pending late;
  EXPECT_EQ(b.Enqueue(Query(2, &late)).code(), absl::StatusCode::kUnavailable);
  EXPECT_EQ(b.EnqueueFrames(std::vector<FrameRequest>(1)).code(), absl::StatusCode::kUnavailable);
}

TEST(DynamicBatcher, TwoWorkersShareOneQueue) {
  FakeBackend w1, w2;
  DynamicBatcher b({&w1, &w2}, Opts(2));
  std::vector<Pending> p(20);
  for (int i = 0; i < 20; ++i) ASSERT_TRUE(b.Enqueue(Query(static_cast<float>(i), &p[i])).ok());
  for (int i = 0; i < 20; ++i) {
    auto r = p[i].future.get();
    ASSERT_TRUE(r.ok());
    EXPECT_EQ(r->actions[0], i);
  }
  EXPECT_EQ(w1.order().size() + w2.order().size(), 20u);
}

TEST(BatchPolicy, DispatchAndDueTimes) {
  BatchPolicy policy(Opts(4, 3));
  const auto t0 = Clock::now();
  EXPECT_EQ(policy.DispatchTime(4, t0), Clock::time_point::min());
  EXPECT_EQ(policy.DispatchTime(3, t0), t0 + std::chrono::milliseconds(3));
  QueryRequest r;
  r.enqueue_time = t0;
  EXPECT_EQ(policy.DueTime(r), t0 + std::chrono::seconds(30));
  r.deadline = t0 + std::chrono::seconds(1);
  EXPECT_EQ(policy.DueTime(r), t0 + std::chrono::seconds(1));
}

}  // namespace
}  // namespace stwam::server
