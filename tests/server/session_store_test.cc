#include "server/session_store.h"

#include <gtest/gtest.h>

#include <atomic>
#include <condition_variable>
#include <mutex>
#include <set>
#include <thread>

namespace stwam::server {
namespace {

struct FakeClock {
  Clock::time_point now{};
  std::function<Clock::time_point()> fn() {
    return [this] { return now; };
  }
};

SessionStoreOptions Options(FakeClock* clock, size_t max_sessions = 4) {
  SessionStoreOptions o;
  o.max_sessions = max_sessions;
  o.idle_timeout = std::chrono::seconds(10);
  o.clock = clock->fn();
  return o;
}

absl::Status EnqueueOk(std::vector<std::shared_ptr<FrameSlot>>) { return absl::OkStatus(); }

TEST(SessionId, Is128BitHexAndUnique) {
  std::set<std::string> ids;
  for (int i = 0; i < 1000; ++i) {
    std::string id = NewSessionId();
    ASSERT_EQ(id.size(), 32u);
    ASSERT_EQ(id.find_first_not_of("0123456789abcdef"), std::string::npos);
    ids.insert(id);
  }
  EXPECT_EQ(ids.size(), 1000u);
}

TEST(SessionStore, CreateGetClose) {
  FakeClock clock;
  SessionStore store(Options(&clock));
  auto s = store.Create({"pick up the cup", nullptr}, "robot-1");
  ASSERT_TRUE(s.ok()) << s.status();
  EXPECT_EQ((*s)->instruction(), "pick up the cup");
  EXPECT_EQ((*s)->client_name(), "robot-1");
  auto got = store.Get((*s)->id());
  ASSERT_TRUE(got.ok());
  EXPECT_EQ(*got, *s);
  EXPECT_TRUE(store.Close((*s)->id()).ok());
  auto gone = store.Get((*s)->id());
  EXPECT_EQ(gone.status().code(), absl::StatusCode::kNotFound);
  EXPECT_NE(gone.status().message().find("unknown session id"), std::string::npos);
  EXPECT_EQ(store.Close((*s)->id()).code(), absl::StatusCode::kNotFound);
}

TEST(SessionStore, SessionsBelongToTheIdentityThatCreatedThem) {
  FakeClock clock;
  SessionStore store(Options(&clock));
  auto alice = store.Create({"a", nullptr}, "robot", "alice");
  ASSERT_TRUE(alice.ok());
  EXPECT_EQ((*alice)->owner(), "alice");
  const std::string id = (*alice)->id();
  ASSERT_TRUE(store.Get(id, "alice").ok());
  // Another identity, or the anonymous one, gets exactly the unknown-id answer.
  for (const char* other : {"bob", "", "alice "}) {
    auto got = store.Get(id, other);
    EXPECT_EQ(got.status().code(), absl::StatusCode::kNotFound) << other;
    EXPECT_EQ(got.status().message(),
              "unknown session id '" + id + "' (never created, closed, or evicted after the idle timeout)");
    EXPECT_EQ(store.Close(id, other).code(), absl::StatusCode::kNotFound) << other;
  }
  EXPECT_TRUE(store.Get(id, "alice").ok());  // Still there after the refused closes.
  EXPECT_TRUE(store.Close(id, "alice").ok());
  EXPECT_EQ(store.CountOwnedBy("alice"), 0u);
}

TEST(SessionStore, PerIdentitySessionLimit) {
  FakeClock clock;
  SessionStoreOptions o = Options(&clock, 10);
  o.max_sessions_per_identity = 2;
  SessionStore store(o);
  auto a1 = store.Create({"a", nullptr}, "", "alice");
  ASSERT_TRUE(a1.ok());
  ASSERT_TRUE(store.Create({"a", nullptr}, "", "alice").ok());
  auto a3 = store.Create({"a", nullptr}, "", "alice");
  EXPECT_EQ(a3.status().code(), absl::StatusCode::kResourceExhausted);
  EXPECT_NE(a3.status().message().find("identity 'alice' has 2 open sessions, the limit is 2"), std::string::npos)
      << a3.status();
  EXPECT_TRUE(store.Create({"b", nullptr}, "", "bob").ok());  // Others are not affected.
  EXPECT_EQ(store.CountOwnedBy("alice"), 2u);
  EXPECT_EQ(store.CountOwnedBy("bob"), 1u);
  // Closing or evicting frees the identity's slots.
  ASSERT_TRUE(store.Close((*a1)->id(), "alice").ok());
  EXPECT_TRUE(store.Create({"a", nullptr}, "", "alice").ok());
  clock.now += std::chrono::seconds(11);
  EXPECT_EQ(store.EvictIdle().size(), 3u);  // alice x2, bob.
  EXPECT_EQ(store.CountOwnedBy("alice"), 0u);
  EXPECT_EQ(store.CountOwnedBy("bob"), 0u);
  EXPECT_TRUE(store.Create({"a", nullptr}, "", "alice").ok());
}

TEST(SessionStore, SessionLimitIsResourceExhausted) {
  FakeClock clock;
  SessionStore store(Options(&clock, 2));
  ASSERT_TRUE(store.Create({"a", nullptr}, "").ok());
  auto b = store.Create({"b", nullptr}, "");
  ASSERT_TRUE(b.ok());
  auto c = store.Create({"c", nullptr}, "");
  EXPECT_EQ(c.status().code(), absl::StatusCode::kResourceExhausted);
  EXPECT_NE(c.status().message().find("session limit of 2"), std::string::npos);
  ASSERT_TRUE(store.Close((*b)->id()).ok());
  EXPECT_TRUE(store.Create({"c", nullptr}, "").ok());
}

TEST(SessionStore, IdleEvictionSparesUsedAndBusySessions) {
  FakeClock clock;
  SessionStore store(Options(&clock));
  auto idle = *store.Create({"a", nullptr}, "");
  auto used = *store.Create({"b", nullptr}, "");
  auto busy = *store.Create({"c", nullptr}, "");
  ASSERT_TRUE(busy->BeginAct(0).ok());
  clock.now += std::chrono::seconds(6);
  ASSERT_TRUE(store.Get(used->id()).ok());  // Touches it.
  clock.now += std::chrono::seconds(6);
  auto evicted = store.EvictIdle();
  ASSERT_EQ(evicted.size(), 1u);
  EXPECT_EQ(evicted[0], idle->id());
  EXPECT_EQ(store.Get(idle->id()).status().code(), absl::StatusCode::kNotFound);
  busy->EndAct();
  clock.now += std::chrono::seconds(20);
  EXPECT_EQ(store.EvictIdle().size(), 2u);
  EXPECT_EQ(store.size(), 0u);
}

TEST(SessionStore, ReaperPeriodIsAQuarterOfTheIdleTimeoutWithinBounds) {
  SessionStoreOptions o;
  o.idle_timeout = std::chrono::seconds(8);
  EXPECT_EQ(SessionStore(o).ReaperPeriod(), std::chrono::seconds(2));
  o.idle_timeout = std::chrono::minutes(5);
  EXPECT_EQ(SessionStore(o).ReaperPeriod(), std::chrono::seconds(5));
  o.idle_timeout = std::chrono::milliseconds(100);
  EXPECT_EQ(SessionStore(o).ReaperPeriod(), std::chrono::milliseconds(50));
  o.idle_timeout = Clock::duration::zero();  // Eviction off: the sweeps still report.
  EXPECT_EQ(SessionStore(o).ReaperPeriod(), std::chrono::milliseconds(50));
}

TEST(SessionStore, ReaperEvictsIdleSessionsInTheBackgroundUntilStopped) {
  std::mutex mu;
  std::condition_variable cv;
  int sweeps = 0;
  std::vector<std::string> evicted;
  std::atomic<int64_t> now_s{0};
  SessionStoreOptions o;
  o.idle_timeout = std::chrono::milliseconds(200);  // A sweep every 50 ms.
  o.clock = [&] { return Clock::time_point(std::chrono::seconds(now_s.load())); };
  SessionStore store(o);
  const std::string id = (*store.Create({"a", nullptr}, ""))->id();
  store.StartReaper([&](const std::vector<std::string>& ids) {
    std::lock_guard<std::mutex> lock(mu);
    ++sweeps;
    evicted.insert(evicted.end(), ids.begin(), ids.end());
    cv.notify_all();
  });
  std::unique_lock<std::mutex> lock(mu);
  ASSERT_TRUE(cv.wait_for(lock, std::chrono::seconds(10), [&] { return sweeps >= 2; }));
  EXPECT_TRUE(evicted.empty());  // Not idle yet on the store's clock.
  now_s = 1;
  ASSERT_TRUE(cv.wait_for(lock, std::chrono::seconds(10), [&] { return !evicted.empty(); }));
  EXPECT_EQ(evicted, std::vector<std::string>{id});
  lock.unlock();
  EXPECT_EQ(store.size(), 0u);
  store.StopReaper();
  lock.lock();
  const int stopped_at = sweeps;
  lock.unlock();
  std::this_thread::sleep_for(std::chrono::milliseconds(200));
  lock.lock();
  EXPECT_EQ(sweeps, stopped_at);
}

TEST(Session, OneActInFlight) {
  FakeClock clock;
  SessionStore store(Options(&clock));
  auto s = *store.Create({"a", nullptr}, "");
  auto t = s->BeginAct(0);
  ASSERT_TRUE(t.ok());
  EXPECT_EQ(t->history.size(), 4u);
  for (const auto& h : t->history) EXPECT_EQ(h, nullptr);  // First frame: current everywhere.
  auto again = s->BeginAct(10);
  EXPECT_EQ(again.status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_NE(again.status().message().find("already has an Act in flight"), std::string::npos);
  s->EndAct();
  t->current->SetReady(std::make_shared<Latent>(Latent{0}));
  auto next = s->BeginAct(10);
  ASSERT_TRUE(next.ok());
  // The first Act's own frame is now history: every offset clamps to step 0.
  for (const auto& h : next->history) EXPECT_EQ(h, t->current);
}

TEST(Session, AddFramesValidatesAllStepsFirst) {
  FakeClock clock;
  SessionStore store(Options(&clock));
  auto s = *store.Create({"a", nullptr}, "");
  auto latest = s->AddFrames({0, 1, 2}, EnqueueOk);
  ASSERT_TRUE(latest.ok());
  EXPECT_EQ(*latest, 2);
  auto bad = s->AddFrames({3, 5, 4}, EnqueueOk);
  EXPECT_EQ(bad.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(bad.status().message().find("frames[2]"), std::string::npos) << bad.status();
  EXPECT_EQ(s->latest_step(), 2);  // Nothing of the bad request was added.
  auto back = s->AddFrames({1}, EnqueueOk);
  EXPECT_EQ(back.status().code(), absl::StatusCode::kFailedPrecondition);
  auto act_back = s->BeginAct(1);
  EXPECT_EQ(act_back.status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_NE(act_back.status().message().find("observation: step 1 is before"), std::string::npos);
}

TEST(Session, EnqueueFailureFailsSlots) {
  FakeClock clock;
  SessionStore store(Options(&clock));
  auto s = *store.Create({"a", nullptr}, "");
  std::vector<std::shared_ptr<FrameSlot>> seen;
  auto r = s->AddFrames({0, 1}, [&](std::vector<std::shared_ptr<FrameSlot>> slots) {
    seen = slots;
    return absl::UnavailableError("stopped");
  });
  EXPECT_EQ(r.status().code(), absl::StatusCode::kUnavailable);
  ASSERT_EQ(seen.size(), 2u);
  EXPECT_TRUE(seen[0]->failed());
  EXPECT_TRUE(seen[1]->failed());
}

TEST(Session, ResetClearsHistoryAndKeepsOrReplacesInstruction) {
  FakeClock clock;
  SessionStore store(Options(&clock));
  auto s = *store.Create({"a", nullptr}, "");
  ASSERT_TRUE(s->AddFrames({5, 6}, EnqueueOk).ok());
  EXPECT_EQ(s->Reset(std::nullopt), 1u);
  EXPECT_EQ(s->instruction(), "a");
  EXPECT_EQ(s->history_size(), 0u);
  EXPECT_TRUE(s->AddFrames({0}, EnqueueOk).ok());  // Steps restart in the new episode.
  EXPECT_EQ(s->Reset(Instruction{"b", nullptr}), 2u);
  EXPECT_EQ(s->instruction(), "b");
  EXPECT_EQ(s->episode(), 2u);
}

TEST(SessionStore, ConcurrentUse) {
  SessionStoreOptions o;
  o.max_sessions = 64;
  SessionStore store(o);
  std::atomic<int> errors{0};
  std::vector<std::thread> threads;
  for (int t = 0; t < 8; ++t) {
    threads.emplace_back([&] {
      for (int i = 0; i < 50; ++i) {
        auto s = store.Create({"x", nullptr}, "");
        if (!s.ok()) {
          ++errors;
          continue;
        }
        for (int step = 0; step < 30; ++step) {
          if (!(*s)->AddFrames({step}, EnqueueOk).ok()) ++errors;
        }
        if (!store.Close((*s)->id()).ok()) ++errors;
        store.EvictIdle();
      }
    });
  }
  for (auto& th : threads) th.join();
  EXPECT_EQ(errors.load(), 0);
  EXPECT_EQ(store.size(), 0u);
}

}  // namespace
}  // namespace stwam::server
