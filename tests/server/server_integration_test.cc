// End-to-end tests against a real `stwam-server --preset tiny` process on ephemeral ports.
#include <gtest/gtest.h>
#include <signal.h>

#include <atomic>
#include <cmath>
#include <cstdlib>
#include <fstream>
#include <future>
#include <nlohmann/json.hpp>
#include <thread>

#include "integration_util.h"
#include "server_process.h"

namespace stwam::server::testing {
namespace {

// ---------------------------------------------------------------------------------------------
// One shared server for the functional tests.

class ServerIntegrationBasic : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    if (ServerBinary().empty()) return;
    server_ = StartServer({"--max_batch_size=8", "--max_queue_delay_ms=100", "--max_sessions=64", "--max_message_mb=1"})
                  .release();
  }
  static void TearDownTestSuite() {
    delete server_;
    server_ = nullptr;
  }
  void SetUp() override {
    REQUIRE_SERVER_BINARY();
    ASSERT_NE(server_, nullptr);
    client_ = std::make_unique<Client>(server_->Channel());
  }

  static ServerProcess* server_;
  std::unique_ptr<Client> client_;
};
ServerProcess* ServerIntegrationBasic::server_ = nullptr;

TEST_F(ServerIntegrationBasic, PolicyInfoDescribesTheTinyModel) {
  v1::PolicyInfo info;
  ASSERT_TRUE(client_->Info(&info).ok());
  EXPECT_EQ(info.api_version(), "stwam.v1");
  EXPECT_EQ(info.model_name(), "stwam-tiny");
  EXPECT_EQ(info.action_dim(), 7);
  EXPECT_EQ(info.state_dim(), 8);
  EXPECT_EQ(info.action_horizon(), 32);
  ASSERT_EQ(info.cameras_size(), 2);
  EXPECT_EQ(info.cameras(0).name(), "front");
  EXPECT_EQ(info.cameras(1).name(), "wrist");
  EXPECT_EQ(info.cameras(1).width(), 48);
  EXPECT_EQ(info.cameras(1).height(), 64);
  EXPECT_EQ(info.cameras(1).x(), 48);
  EXPECT_EQ(std::vector<int>(info.history_offsets().begin(), info.history_offsets().end()),
            (std::vector<int>{-24, -16, -8, -1}));
  EXPECT_DOUBLE_EQ(info.control_hz(), 20.0);
  EXPECT_EQ(info.replan_steps(), 10);
  EXPECT_EQ(info.encodings_size(), 3);
  EXPECT_EQ(info.max_batch_size(), 8);
  EXPECT_EQ(info.max_message_bytes(), 1 << 20);
  EXPECT_EQ(info.max_sessions(), 64);
  EXPECT_DOUBLE_EQ(info.rtc_beta(), 5.0);
  EXPECT_EQ(info.rtc_training_max_delay(), 0);
}

TEST_F(ServerIntegrationBasic, HealthAndReflection) {
  auto health = grpc::health::v1::Health::NewStub(server_->Channel());
  for (const char* service : {"", "stwam.v1.PolicyService"}) {
    grpc::ClientContext ctx;
    grpc::health::v1::HealthCheckRequest req;
    req.set_service(service);
    grpc::health::v1::HealthCheckResponse resp;
    ASSERT_TRUE(health->Check(&ctx, req, &resp).ok()) << service;
    EXPECT_EQ(resp.status(), grpc::health::v1::HealthCheckResponse::SERVING) << service;
  }
  auto services = ReflectionServices(server_->Channel());
  EXPECT_NE(std::find(services.begin(), services.end(), "stwam.v1.PolicyService"), services.end())
      << "reflection listed " << services.size() << " services";
  EXPECT_NE(std::find(services.begin(), services.end(), "grpc.health.v1.Health"), services.end());
}

TEST_F(ServerIntegrationBasic, EveryRpcThroughASessionLifecycle) {
  const std::string id = client_->MustCreate();
  EXPECT_EQ(id.size(), 32u);
  v1::PushFramesResponse pushed;
  ASSERT_TRUE(client_->Push(id, {Obs(0, 1), Obs(1, 2), Obs(2, 3)}, &pushed).ok());
  EXPECT_EQ(pushed.accepted(), 3);
  EXPECT_EQ(pushed.latest_step(), 2);
  v1::ActionChunk chunk = client_->MustAct(id, Obs(3, 4, 11));
  EXPECT_EQ(chunk.session_id(), id);
  EXPECT_EQ(chunk.step(), 3);
  EXPECT_EQ(chunk.horizon(), 32);
  EXPECT_EQ(chunk.action_dim(), 7);
  ASSERT_EQ(chunk.actions_size(), 32 * 7);
  for (float a : chunk.actions()) ASSERT_TRUE(std::isfinite(a));
  EXPECT_EQ(chunk.noise_seed(), 11u);
  EXPECT_EQ(chunk.episode(), 0u);
  EXPECT_GE(chunk.timings().batch_size(), 1);
  EXPECT_GT(chunk.timings().inference_ms(), 0);
  EXPECT_GE(chunk.timings().server_ms(), chunk.timings().inference_ms());

  uint64_t episode = 0;
  ASSERT_TRUE(client_->Reset(id, std::string("open the drawer"), &episode).ok());
  EXPECT_EQ(episode, 1u);
  // A new episode: step 0 is fine again.
  v1::ActionChunk after_reset = client_->MustAct(id, Obs(0, 4, 11));
  EXPECT_EQ(after_reset.episode(), 1u);
  ASSERT_TRUE(client_->Reset(id, std::nullopt).ok());

  ASSERT_TRUE(client_->Close(id).ok());
  v1::ActionChunk none;
  EXPECT_TRUE(StatusIs(client_->Act(id, Obs(5, 1), &none), grpc::StatusCode::NOT_FOUND, "unknown session id"));
  EXPECT_TRUE(StatusIs(client_->Close(id), grpc::StatusCode::NOT_FOUND, "unknown session id"));
  EXPECT_TRUE(StatusIs(client_->Reset(id, std::nullopt), grpc::StatusCode::NOT_FOUND, "unknown session id"));
  EXPECT_TRUE(StatusIs(client_->Push(id, {Obs(6, 1)}), grpc::StatusCode::NOT_FOUND, "unknown session id"));
}

TEST_F(ServerIntegrationBasic, SeedsMakeChunksReproducible) {
  const std::string a = client_->MustCreate(), b = client_->MustCreate();
  v1::ActionChunk ca = client_->MustAct(a, Obs(0, 5, 123));
  v1::ActionChunk cb = client_->MustAct(b, Obs(0, 5, 123));
  EXPECT_LE(MaxAbsDiff(ca, cb), kTol);
  const std::string c = client_->MustCreate();
  v1::ActionChunk other_seed = client_->MustAct(c, Obs(0, 5, 124));
  EXPECT_GT(MaxAbsDiff(ca, other_seed), 1e-3);
  // Without a seed the server picks one and reports it; replaying with it reproduces the chunk.
  const std::string d = client_->MustCreate(), e = client_->MustCreate();
  v1::ActionChunk picked = client_->MustAct(d, Obs(0, 5));
  v1::ActionChunk replay = client_->MustAct(e, Obs(0, 5, picked.noise_seed()));
  EXPECT_LE(MaxAbsDiff(picked, replay), kTol);
  for (const auto& id : {a, b, c, d, e}) EXPECT_TRUE(client_->Close(id).ok());
}

// The executing chunk's actions from `from_step` on, as the next query's real-time-chunking prefix.
v1::RealTimeChunking RtcFrom(const v1::ActionChunk& executing, int from_step, int delay, int execution_horizon) {
  v1::RealTimeChunking rtc;
  const int dim = executing.action_dim();
  rtc.mutable_prefix()->Add(executing.actions().begin() + from_step * dim, executing.actions().end());
  rtc.set_prefix_steps(executing.horizon() - from_step);
  rtc.set_delay(delay);
  rtc.set_execution_horizon(execution_horizon);
  return rtc;
}

// Sessions with different delays, and one without RTC, in concurrent (batched) calls: each gets its
// frozen prefix back exactly, and the plain one what it gets alone.
TEST_F(ServerIntegrationBasic, RealTimeChunkingPerSessionInOneBatch) {
  const std::string a = client_->MustCreate(), b = client_->MustCreate(), plain = client_->MustCreate();
  const v1::ActionChunk first_a = client_->MustAct(a, Obs(0, 2, 11));
  const v1::ActionChunk first_b = client_->MustAct(b, Obs(0, 3, 12));
  client_->MustAct(plain, Obs(0, 4, 13));
  const v1::RealTimeChunking rtc_a = RtcFrom(first_a, 8, 4, 8), rtc_b = RtcFrom(first_b, 8, 2, 12);
  v1::ActionChunk ca, cb, cp;
  auto fa = std::async(std::launch::async, [&] { return client_->Act(a, Obs(8, 2, 21), &ca, &rtc_a); });
  auto fb = std::async(std::launch::async, [&] { return client_->Act(b, Obs(8, 3, 22), &cb, &rtc_b); });
  auto fp = std::async(std::launch::async, [&] { return client_->Act(plain, Obs(8, 4, 23), &cp); });
  ASSERT_TRUE(fa.get().ok());
  ASSERT_TRUE(fb.get().ok());
  ASSERT_TRUE(fp.get().ok());
  for (const auto& [chunk, rtc] : {std::pair{&ca, &rtc_a}, std::pair{&cb, &rtc_b}}) {
    ASSERT_EQ(chunk->actions_size(), 32 * 7);
    for (int i = 0; i < rtc->delay() * 7; ++i) EXPECT_NEAR(chunk->actions(i), rtc->prefix(i), 1e-5) << i;
  }
  // The same query without RTC in a fresh session, alone, reproduces the plain one.
  const std::string replay = client_->MustCreate();
  client_->MustAct(replay, Obs(0, 4, 13));
  EXPECT_LE(MaxAbsDiff(cp, client_->MustAct(replay, Obs(8, 4, 23))), kTol);
  for (const auto& id : {a, b, plain, replay}) EXPECT_TRUE(client_->Close(id).ok());
}

TEST_F(ServerIntegrationBasic, RealTimeChunkingLimitsAreInvalidArgument) {
  const std::string id = client_->MustCreate();
  const v1::ActionChunk first = client_->MustAct(id, Obs(0, 1, 5));
  struct Case {
    v1::RealTimeChunking rtc;
    std::string needle;
  };
  std::vector<Case> cases = {
      {RtcFrom(first, 8, 9, 8), "rtc.delay 9 must be <= rtc.execution_horizon 8"},
      {RtcFrom(first, 8, 4, 29), "rtc.execution_horizon 29 must be <= action_horizon - rtc.delay = 28"},
      {RtcFrom(first, 30, 4, 8), "rtc.prefix_steps 2 must be between rtc.delay = 4 and action_horizon = 32"},
  };
  cases.push_back({RtcFrom(first, 8, 4, 8), "rtc.prefix has 167 values; rtc.prefix_steps x action_dim = 168"});
  cases.back().rtc.mutable_prefix()->RemoveLast();
  cases.push_back({RtcFrom(first, 8, 4, 8), "rtc.prefix[3] is not finite; all values must be"});
  cases.back().rtc.set_prefix(3, std::nanf(""));
  int64_t step = 1;
  for (const auto& c : cases) {
    v1::ActionChunk chunk;
    grpc::Status st = client_->Act(id, Obs(step, 1, 5), &chunk, &c.rtc);
    EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << c.needle;
    EXPECT_NE(st.error_message().find(c.needle), std::string::npos) << st.error_message();
  }
  v1::ActionChunk ok;
  EXPECT_TRUE(client_->Act(id, Obs(step, 1, 5), &ok).ok());  // The rejected calls left the session usable.
  EXPECT_TRUE(client_->Close(id).ok());
}

TEST_F(ServerIntegrationBasic, SixteenConcurrentSessionsBatchedEqualUnbatched) {
  constexpr int kN = 16;
  std::vector<std::string> ids(kN);
  for (auto& id : ids) id = client_->MustCreate();
  // Each session has its own history (two frames) and its own query.
  for (int i = 0; i < kN; ++i) ASSERT_TRUE(client_->Push(ids[i], {Obs(0, 10 + i), Obs(5, 40 + i)}).ok());
  std::vector<v1::ActionChunk> batched(kN);
  std::vector<grpc::Status> status(kN);
  std::atomic<int> ready{0};
  std::vector<std::thread> threads;
  for (int i = 0; i < kN; ++i) {
    threads.emplace_back([&, i] {
      ++ready;
      while (ready.load() < kN) std::this_thread::yield();
      status[i] = client_->Act(ids[i], Obs(9, 70 + i, 1000 + i), &batched[i]);
    });
  }
  for (auto& t : threads) t.join();
  int max_batch = 0;
  for (int i = 0; i < kN; ++i) {
    ASSERT_TRUE(status[i].ok()) << status[i].error_message();
    EXPECT_EQ(batched[i].session_id(), ids[i]);
    EXPECT_EQ(batched[i].step(), 9);
    max_batch = std::max(max_batch, batched[i].timings().batch_size());
  }
  EXPECT_GT(max_batch, 1) << "the 16 queries were never batched";
  // The same inputs one at a time, in fresh sessions.
  for (int i = 0; i < kN; ++i) {
    const std::string solo = client_->MustCreate();
    ASSERT_TRUE(client_->Push(solo, {Obs(0, 10 + i), Obs(5, 40 + i)}).ok());
    v1::ActionChunk alone = client_->MustAct(solo, Obs(9, 70 + i, 1000 + i));
    EXPECT_EQ(alone.timings().batch_size(), 1);
    EXPECT_LE(MaxAbsDiff(batched[i], alone), kTol) << "session " << i;
    ASSERT_TRUE(client_->Close(solo).ok());
  }
  // And the sessions really got different answers.
  for (int i = 1; i < kN; ++i) EXPECT_GT(MaxAbsDiff(batched[0], batched[i]), 1e-3) << i;
  for (const auto& id : ids) EXPECT_TRUE(client_->Close(id).ok());
}

std::vector<int64_t> HistorySteps(const v1::ActionChunk& c) {
  return std::vector<int64_t>(c.history_steps().begin(), c.history_steps().end());
}

// The tiny preset has CAIR off, so history latents do not change its actions; which frames a query
// read is checked through ActionChunk.history_steps (offsets -24, -16, -8, -1).
TEST_F(ServerIntegrationBasic, HistoryOffsetsClampingAndGaps) {
  auto frames = [](std::vector<int> steps) {
    std::vector<v1::Observation> out;
    for (int s : steps) out.push_back(Obs(s, s));
    return out;
  };
  auto range = [](int from, int to) {
    std::vector<int> v;
    for (int s = from; s < to; ++s) v.push_back(s);
    return v;
  };
  auto run = [&](const std::vector<v1::Observation>& pushed, int64_t step) {
    const std::string id = client_->MustCreate();
    for (size_t i = 0; i < pushed.size(); i += 20) {  // 20 frames per request stay under 1 MiB.
      std::vector<v1::Observation> part(pushed.begin() + i, pushed.begin() + std::min(pushed.size(), i + 20));
      EXPECT_TRUE(client_->Push(id, part).ok());
    }
    std::vector<int64_t> got = HistorySteps(client_->MustAct(id, Obs(step, 2, 1)));
    EXPECT_TRUE(client_->Close(id).ok());
    return got;
  };
  using S = std::vector<int64_t>;
  EXPECT_EQ(run({}, 0), (S{0, 0, 0, 0}));                         // Episode start: the current frame.
  EXPECT_EQ(run({}, 7), (S{7, 7, 7, 7}));                         // Episodes may start at any step.
  EXPECT_EQ(run(frames(range(0, 10)), 10), (S{0, 0, 2, 9}));      // Clamped to the first frame.
  EXPECT_EQ(run(frames(range(0, 40)), 40), (S{16, 24, 32, 39}));  // Exact offsets.
  EXPECT_EQ(run(frames(range(0, 100)), 100), (S{76, 84, 92, 99}));
  EXPECT_EQ(run(frames({0, 10, 20, 30}), 40), (S{10, 20, 30, 30}));  // Gaps: nearest earlier frame.
  EXPECT_EQ(run(frames({5}), 10), (S{5, 5, 5, 5}));
  EXPECT_EQ(run(frames({3, 39}), 40), (S{3, 3, 3, 39}));

  // Act observations become history too, mixed with pushed frames.
  const std::string id = client_->MustCreate();
  EXPECT_EQ(HistorySteps(client_->MustAct(id, Obs(0, 1))), (S{0, 0, 0, 0}));
  EXPECT_EQ(HistorySteps(client_->MustAct(id, Obs(10, 1))), (S{0, 0, 0, 0}));
  ASSERT_TRUE(client_->Push(id, frames(range(11, 20))).ok());
  EXPECT_EQ(HistorySteps(client_->MustAct(id, Obs(20, 1))), (S{0, 0, 12, 19}));
  ASSERT_TRUE(client_->Push(id, frames(range(21, 30))).ok());
  EXPECT_EQ(HistorySteps(client_->MustAct(id, Obs(30, 1))), (S{0, 14, 22, 29}));
  // A frame pushed at the step of the next query is superseded by the query's own observation.
  ASSERT_TRUE(client_->Push(id, frames({31, 40})).ok());
  EXPECT_EQ(HistorySteps(client_->MustAct(id, Obs(40, 1))), (S{16, 24, 31, 31}));
  EXPECT_EQ(HistorySteps(client_->MustAct(id, Obs(41, 1))), (S{17, 25, 31, 40}));
  EXPECT_TRUE(client_->Close(id).ok());
}

TEST_F(ServerIntegrationBasic, ResetStartsAFreshHistory) {
  const std::string id = client_->MustCreate();
  std::vector<v1::Observation> old;
  for (int s = 0; s < 30; ++s) old.push_back(Obs(s, 3));
  ASSERT_TRUE(client_->Push(id, old).ok());
  ASSERT_TRUE(client_->Reset(id, std::nullopt).ok());
  ASSERT_TRUE(client_->Push(id, {Obs(3, 3)}).ok());  // Steps restart: 3 < 29 is fine now.
  v1::ActionChunk after = client_->MustAct(id, Obs(10, 2, 5));
  EXPECT_EQ(HistorySteps(after), (std::vector<int64_t>{3, 3, 3, 3}));
  EXPECT_EQ(after.episode(), 1u);
  const std::string fresh = client_->MustCreate();
  v1::ActionChunk ref = client_->MustAct(fresh, Obs(0, 2, 5));
  EXPECT_LE(MaxAbsDiff(after, ref), kTol);  // Same observation, instruction and seed.
  // A new instruction is accepted with the reset. (Its effect on the actions cannot be seen with
  // the tiny preset: text.max_length is 16 character tokens, all taken by the prompt template.)
  uint64_t episode = 0;
  ASSERT_TRUE(client_->Reset(id, std::string("a completely different task"), &episode).ok());
  EXPECT_EQ(episode, 2u);
  EXPECT_EQ(client_->MustAct(id, Obs(0, 2, 5)).actions_size(), 32 * 7);
  EXPECT_TRUE(client_->Close(id).ok());
  EXPECT_TRUE(client_->Close(fresh).ok());
}

TEST_F(ServerIntegrationBasic, BadInputsGetPreciseErrorsAndOthersKeepBeingServed) {
  const std::string victim = client_->MustCreate();
  const std::string bystander = client_->MustCreate();
  int64_t bystander_step = 0;
  auto bystander_ok = [&] {
    v1::ActionChunk c;
    grpc::Status st = client_->Act(bystander, Obs(bystander_step++, 1, 3), &c);
    return st.ok() && c.actions_size() == 32 * 7;
  };
  v1::ActionChunk chunk;
  struct Case {
    const char* what;
    v1::Observation obs;
    grpc::StatusCode code;
    std::string needle;
  };
  std::vector<Case> cases;
  {
    auto o = Obs(0, 1);
    o.mutable_images(1)->set_camera("top");
    cases.push_back({"unknown camera", o, grpc::StatusCode::INVALID_ARGUMENT, "unknown camera 'top'"});
  }
  {
    auto o = Obs(0, 1);
    o.mutable_images()->RemoveLast();
    cases.push_back({"missing camera", o, grpc::StatusCode::INVALID_ARGUMENT, "missing camera 'wrist'"});
  }
  {
    auto o = Obs(0, 1);
    *o.mutable_images(1) = Camera("front", Pixels(1));
    cases.push_back(
        {"duplicate camera", o, grpc::StatusCode::INVALID_ARGUMENT, "camera 'front': appears more than once"});
  }
  {
    auto o = Obs(0, 1);
    *o.mutable_images(0) = Camera("front", "\xff\xd8\xff\xe0 definitely not a jpeg \xff\xd9", kW, kH, v1::JPEG);
    cases.push_back({"corrupt jpeg", o, grpc::StatusCode::INVALID_ARGUMENT, "camera 'front': corrupt JPEG data"});
  }
  {
    auto o = Obs(0, 1);
    *o.mutable_images(1) = Camera("wrist", Pixels(1, 64, 64), 64, 64);
    cases.push_back({"wrong size", o, grpc::StatusCode::INVALID_ARGUMENT,
                     "camera 'wrist': image is 64x64 (width x height) but the model expects 48x64"});
  }
  {
    auto o = Obs(0, 1);
    o.mutable_images(0)->mutable_data()->resize(100);
    cases.push_back({"raw byte count", o, grpc::StatusCode::INVALID_ARGUMENT,
                     "RAW_RGB8 data has 100 bytes, expected width*height*3 = 9216"});
  }
  {
    auto o = Obs(0, 1);
    o.set_state(3, std::nanf(""));
    cases.push_back({"NaN state", o, grpc::StatusCode::INVALID_ARGUMENT, "observation: state[3] is NaN"});
  }
  {
    auto o = Obs(0, 1);
    o.set_state(0, INFINITY);
    cases.push_back({"inf state", o, grpc::StatusCode::INVALID_ARGUMENT, "state[0] is +inf"});
  }
  {
    auto o = Obs(0, 1);
    o.mutable_state()->RemoveLast();
    cases.push_back({"short state", o, grpc::StatusCode::INVALID_ARGUMENT, "state has 7 values"});
  }
  {
    auto o = Obs(0, 1);
    *o.mutable_images(0) = Camera("front", std::string(2 << 20, 'x'));
    cases.push_back({"oversized message", o, grpc::StatusCode::RESOURCE_EXHAUSTED, "larger than max"});
  }
  for (const auto& c : cases) {
    EXPECT_TRUE(StatusIs(client_->Act(victim, c.obs, &chunk), c.code, c.needle)) << c.what;
    EXPECT_TRUE(bystander_ok()) << "after " << c.what;
  }
  // The victim session is still usable, then a backwards step is refused.
  ASSERT_TRUE(client_->Act(victim, Obs(10, 1), &chunk).ok());
  EXPECT_TRUE(StatusIs(client_->Act(victim, Obs(9, 1), &chunk), grpc::StatusCode::FAILED_PRECONDITION,
                       "step 9 is before the session's latest step 10"));
  EXPECT_TRUE(StatusIs(client_->Push(victim, {Obs(4, 1)}), grpc::StatusCode::FAILED_PRECONDITION,
                       "frames[0]: step 4 is before the session's latest step 10"));
  EXPECT_TRUE(StatusIs(client_->Push(victim, {Obs(12, 1), Obs(11, 1)}), grpc::StatusCode::INVALID_ARGUMENT,
                       "frames[1]: step 11 does not follow step 12"));
  EXPECT_TRUE(StatusIs(client_->Act("no-such-session", Obs(0, 1), &chunk), grpc::StatusCode::NOT_FOUND,
                       "unknown session id 'no-such-session'"));
  std::string id;
  EXPECT_TRUE(StatusIs(client_->Create("", &id), grpc::StatusCode::INVALID_ARGUMENT, "instruction is empty"));
  {
    grpc::ClientContext ctx;
    client_->Prepare(&ctx);
    v1::ActRequest req;
    req.set_session_id(victim);
    EXPECT_TRUE(StatusIs(client_->stub()->Act(&ctx, req, &chunk), grpc::StatusCode::INVALID_ARGUMENT,
                         "observation is missing"));
  }
  EXPECT_TRUE(bystander_ok());
  EXPECT_TRUE(client_->Close(victim).ok());
  EXPECT_TRUE(client_->Close(bystander).ok());
}

TEST_F(ServerIntegrationBasic, StreamSessionCarriesFramesAndQueries) {
  const std::string id = client_->MustCreate();
  grpc::ClientContext ctx;
  client_->Prepare(&ctx);
  auto stream = client_->stub()->StreamSession(&ctx);
  v1::StreamRequest req;
  v1::StreamResponse resp;

  req.set_request_id(1);
  req.set_session_id(id);
  *req.mutable_frames()->add_frames() = Obs(0, 1);
  ASSERT_TRUE(stream->Write(req));
  ASSERT_TRUE(stream->Read(&resp));
  EXPECT_EQ(resp.request_id(), 1u);
  ASSERT_TRUE(resp.has_frames()) << resp.DebugString();
  EXPECT_EQ(resp.frames().accepted(), 1);

  req.Clear();
  req.set_request_id(2);
  req.set_session_id(id);
  *req.mutable_act()->mutable_observation() = Obs(1, 2, 9);
  ASSERT_TRUE(stream->Write(req));
  ASSERT_TRUE(stream->Read(&resp));
  EXPECT_EQ(resp.request_id(), 2u);
  ASSERT_TRUE(resp.has_chunk()) << resp.DebugString();
  const v1::ActionChunk streamed = resp.chunk();
  EXPECT_EQ(streamed.step(), 1);

  // A bad message is answered with an error and the stream goes on.
  req.Clear();
  req.set_request_id(3);
  req.set_session_id(id);
  *req.mutable_act()->mutable_observation() = Obs(2, 2);
  req.mutable_act()->mutable_observation()->set_state(0, std::nanf(""));
  ASSERT_TRUE(stream->Write(req));
  ASSERT_TRUE(stream->Read(&resp));
  EXPECT_EQ(resp.request_id(), 3u);
  ASSERT_TRUE(resp.has_error());
  EXPECT_EQ(resp.error().code(), static_cast<int>(grpc::StatusCode::INVALID_ARGUMENT));
  EXPECT_NE(resp.error().message().find("state[0] is NaN"), std::string::npos);

  req.Clear();
  req.set_request_id(4);
  req.set_session_id(id);
  *req.mutable_act()->mutable_observation() = Obs(2, 2);
  ASSERT_TRUE(stream->Write(req));
  ASSERT_TRUE(stream->Read(&resp));
  EXPECT_EQ(resp.request_id(), 4u);
  EXPECT_TRUE(resp.has_chunk());
  stream->WritesDone();
  EXPECT_TRUE(stream->Finish().ok());

  // The streamed chunk equals the unary answer for the same history, observation and seed.
  const std::string unary = client_->MustCreate();
  ASSERT_TRUE(client_->Push(unary, {Obs(0, 1)}).ok());
  EXPECT_LE(MaxAbsDiff(streamed, client_->MustAct(unary, Obs(1, 2, 9))), kTol);
  EXPECT_TRUE(client_->Close(id).ok());
  EXPECT_TRUE(client_->Close(unary).ok());
}

TEST_F(ServerIntegrationBasic, MetricsAreScrapedAndParsed) {
  const std::string id = client_->MustCreate();
  for (int s = 0; s < 3; ++s) client_->MustAct(id, Obs(s * 10, 1));
  ASSERT_TRUE(client_->Push(id, {Obs(31, 1), Obs(32, 1)}).ok());
  v1::ActionChunk bad;
  ASSERT_FALSE(client_->Act(id, Obs(1, 1), &bad).ok());  // Backwards: FAILED_PRECONDITION.
  const std::string text = HttpGet(server_->metrics_port(), "/metrics");
  ASSERT_FALSE(text.empty());
  auto m = ParsePrometheus(text);
  for (const char* name : {"stwam_request_duration_seconds", "stwam_queue_duration_seconds",
                           "stwam_inference_duration_seconds", "stwam_batch_size", "stwam_requests_total",
                           "stwam_frames_total", "stwam_sessions_active", "stwam_queue_depth", "stwam_model_ready"}) {
    EXPECT_NE(text.find(std::string("# TYPE ") + name), std::string::npos) << name;
  }
  EXPECT_GE(m["stwam_requests_total{code=\"OK\",rpc=\"Act\"}"], 3);
  EXPECT_GE(m["stwam_requests_total{code=\"FAILED_PRECONDITION\",rpc=\"Act\"}"], 1);
  EXPECT_GE(m["stwam_requests_total{code=\"OK\",rpc=\"PushFrames\"}"], 1);
  EXPECT_GE(m["stwam_frames_total"], 5);
  EXPECT_GE(m["stwam_sessions_active"], 1);
  EXPECT_EQ(m["stwam_model_ready"], 1);
  EXPECT_GE(m["stwam_batch_size_count"], 3);
  EXPECT_GE(m["stwam_queue_duration_seconds_count"], 3);
  // Buckets span 1 ms .. 10 s and are cumulative.
  const std::string act_ok = "stwam_request_duration_seconds_bucket{code=\"OK\",rpc=\"Act\",le=\"";
  ASSERT_TRUE(m.count(act_ok + "0.001\"}"));
  ASSERT_TRUE(m.count(act_ok + "10\"}"));
  EXPECT_LE(m[act_ok + "0.001\"}"], m[act_ok + "0.1\"}"]);
  EXPECT_LE(m[act_ok + "0.1\"}"], m[act_ok + "10\"}"]);
  EXPECT_EQ(m[act_ok + "+Inf\"}"], m["stwam_request_duration_seconds_count{code=\"OK\",rpc=\"Act\"}"]);
  EXPECT_GT(m["stwam_inference_duration_seconds_sum{stage=\"total\"}"], 0);
  EXPECT_TRUE(client_->Close(id).ok());
}

TEST_F(ServerIntegrationBasic, LoadgenReportsChunks) {
  if (LoadgenBinary().empty()) GTEST_SKIP() << "no stwam-loadgen in this build";
  TempDir dir;
  const std::string out = dir.File("loadgen.json");
  const std::string cmd = LoadgenBinary() + " --server=" + server_->address() +
                          " --sessions=2 --duration_s=2 --warmup_s=0.2 --json > " + out;
  ASSERT_EQ(std::system(cmd.c_str()), 0);
  std::ifstream in(out);
  nlohmann::json j = nlohmann::json::parse(in);
  EXPECT_GT(j["chunks"].get<int>(), 0);
  EXPECT_EQ(j["errors"].get<int>(), 0);
  EXPECT_GT(j["latency_ms"]["p50"].get<double>(), 0);
  EXPECT_LE(j["latency_ms"]["p50"].get<double>(), j["latency_ms"]["p99"].get<double>());
}

// ---------------------------------------------------------------------------------------------

// Full ST-WAM (CAIR on, tiny Qwen3-VL) behind the server: the vision-language stage runs and the
// chunks stay reproducible per seed.
TEST(ServerIntegrationCair, FullStwamWithCairServesChunks) {
  REQUIRE_SERVER_BINARY();
  auto server = StartServer({"--preset=tiny-cair"});
  ASSERT_NE(server, nullptr);
  Client client(server->Channel());
  const std::string a = client.MustCreate(), b = client.MustCreate();
  v1::ActionChunk ca = client.MustAct(a, Obs(0, 5, 77));
  v1::ActionChunk cb = client.MustAct(b, Obs(0, 5, 77));
  ASSERT_EQ(ca.actions_size(), 32 * 7);
  for (float x : ca.actions()) ASSERT_TRUE(std::isfinite(x));
  EXPECT_GT(ca.timings().vlm_ms(), 0.0);
  EXPECT_GT(ca.timings().cair_ms(), 0.0);
  EXPECT_LE(MaxAbsDiff(ca, cb), kTol);
  v1::ActionChunk other = client.MustAct(a, Obs(1, 6, 78));
  EXPECT_GT(MaxAbsDiff(ca, other), 1e-3);
}

TEST(ServerIntegrationLimits, SessionLimitAndIdleEviction) {
  REQUIRE_SERVER_BINARY();
  auto server = StartServer({"--max_sessions=2", "--session_idle_timeout_s=1"});
  ASSERT_NE(server, nullptr);
  Client client(server->Channel());
  const std::string a = client.MustCreate(), b = client.MustCreate();
  std::string c;
  EXPECT_TRUE(StatusIs(client.Create("x", &c), grpc::StatusCode::RESOURCE_EXHAUSTED, "session limit of 2"));
  v1::ActionChunk chunk;
  EXPECT_TRUE(client.Act(b, Obs(0, 1), &chunk).ok());  // Everyone else is still served.

  // `b` stays busy; `a` idles past the 1 s timeout and is evicted.
  for (int i = 1; i <= 10; ++i) {
    ASSERT_TRUE(client.Push(b, {Obs(i, 1)}).ok());
    std::this_thread::sleep_for(std::chrono::milliseconds(250));
  }
  EXPECT_TRUE(
      StatusIs(client.Act(a, Obs(0, 1), &chunk), grpc::StatusCode::NOT_FOUND, "evicted after the idle timeout"));
  EXPECT_TRUE(client.Act(b, Obs(11, 1), &chunk).ok());
  // The freed slot can be used again.
  EXPECT_TRUE(client.Create("y", &c).ok());
  EXPECT_EQ(server->Signal(SIGTERM, seconds(60)), 0);
}

TEST(ServerIntegrationCancel, CancelledAndExpiredQueriesAreDroppedBeforeTheModel) {
  REQUIRE_SERVER_BINARY();
  // A long queue delay keeps a lone query queued long enough to cancel it there.
  auto server = StartServer({"--max_queue_delay_ms=1500"});
  ASSERT_NE(server, nullptr);
  Client client(server->Channel());
  const std::string id = client.MustCreate();
  {
    grpc::ClientContext ctx;
    v1::ActRequest req;
    req.set_session_id(id);
    *req.mutable_observation() = Obs(0, 1);
    v1::ActionChunk chunk;
    auto result = std::async(std::launch::async, [&] { return client.stub()->Act(&ctx, req, &chunk); });
    std::this_thread::sleep_for(std::chrono::milliseconds(300));
    ctx.TryCancel();
    EXPECT_EQ(result.get().error_code(), grpc::StatusCode::CANCELLED);
  }
  {
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::milliseconds(300));
    v1::ActRequest req;
    req.set_session_id(client.MustCreate());
    *req.mutable_observation() = Obs(0, 1);
    v1::ActionChunk chunk;
    EXPECT_EQ(client.stub()->Act(&ctx, req, &chunk).error_code(), grpc::StatusCode::DEADLINE_EXCEEDED);
  }
  // Wait for the batcher to drop them (at dispatch time), then check the model never saw them.
  std::map<std::string, double> m;
  for (int i = 0; i < 100; ++i) {
    m = ParsePrometheus(HttpGet(server->metrics_port(), "/metrics"));
    if (m["stwam_requests_total{code=\"CANCELLED\",rpc=\"Act\"}"] >= 2) break;
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
  EXPECT_EQ(m["stwam_requests_total{code=\"CANCELLED\",rpc=\"Act\"}"], 2);
  EXPECT_EQ(m["stwam_batch_size_count"], 0);
  EXPECT_EQ(m["stwam_queue_depth"], 0);
  // The session is usable again; the cancelled observation (step 0) is not used as history.
  v1::ActionChunk chunk;
  EXPECT_TRUE(client.Act(id, Obs(1, 1), &chunk).ok());
  EXPECT_EQ(HistorySteps(chunk), (std::vector<int64_t>{1, 1, 1, 1}));
  EXPECT_EQ(server->Signal(SIGTERM, seconds(60)), 0);
}

TEST(ServerIntegrationAuth, BearerTokenAcceptsTheRightClientOnly) {
  REQUIRE_SERVER_BINARY();
  TempDir dir;
  const std::string token_file = dir.File("token");
  std::ofstream(token_file) << "s3cret-token\n";
  auto server = StartServer({"--auth_token_file=" + token_file});
  ASSERT_NE(server, nullptr);
  v1::PolicyInfo info;
  EXPECT_TRUE(Client(server->Channel(), "s3cret-token").Info(&info).ok());
  EXPECT_TRUE(StatusIs(Client(server->Channel()).Info(&info), grpc::StatusCode::UNAUTHENTICATED, "missing"));
  EXPECT_TRUE(StatusIs(Client(server->Channel(), "s3cret-tokeN").Info(&info), grpc::StatusCode::UNAUTHENTICATED,
                       "invalid bearer token"));
  Client good(server->Channel(), "s3cret-token");
  const std::string id = good.MustCreate();
  v1::ActionChunk chunk;
  EXPECT_TRUE(StatusIs(Client(server->Channel(), "nope").Act(id, Obs(0, 1), &chunk), grpc::StatusCode::UNAUTHENTICATED,
                       "invalid bearer token"));
  EXPECT_TRUE(good.Act(id, Obs(0, 1), &chunk).ok());
  {
    grpc::ClientContext ctx;
    auto stream = Client(server->Channel()).stub()->StreamSession(&ctx);
    stream->WritesDone();
    EXPECT_EQ(stream->Finish().error_code(), grpc::StatusCode::UNAUTHENTICATED);
  }
  EXPECT_EQ(server->Signal(SIGTERM, seconds(60)), 0);
}

TEST(ServerIntegrationTls, ServerTlsAndMutualTls) {
  REQUIRE_SERVER_BINARY();
  auto pki = MakePki();
  if (!pki->ok) GTEST_SKIP() << "openssl could not make test certificates";
  const std::vector<std::string> tls = {"--tls_cert=" + pki->File("server.pem"),
                                        "--tls_key=" + pki->File("server.key")};
  {
    auto server = StartServer(tls, Tls(*pki, "ca"));
    ASSERT_NE(server, nullptr);
    EXPECT_TRUE(InfoOk(*server, Tls(*pki, "ca")));
    EXPECT_FALSE(InfoOk(*server, grpc::InsecureChannelCredentials()));
    EXPECT_FALSE(InfoOk(*server, Tls(*pki, "other_ca")));  // Does not trust the server's CA.
    EXPECT_EQ(server->Signal(SIGTERM, seconds(60)), 0);
  }
  {
    auto mtls = tls;
    mtls.push_back("--tls_client_ca=" + pki->File("ca.pem"));
    auto server = StartServer(mtls, Tls(*pki, "ca", "client"));
    ASSERT_NE(server, nullptr);
    EXPECT_TRUE(InfoOk(*server, Tls(*pki, "ca", "client")));
    EXPECT_FALSE(InfoOk(*server, Tls(*pki, "ca")));           // No client certificate.
    EXPECT_FALSE(InfoOk(*server, Tls(*pki, "ca", "rogue")));  // Client certificate from another CA.
    EXPECT_FALSE(InfoOk(*server, grpc::InsecureChannelCredentials()));
    EXPECT_EQ(server->Signal(SIGTERM, seconds(60)), 0);
  }
}

// ---------------------------------------------------------------------------------------------

TEST(ServerIntegrationLifecycle, NotServingUntilTheModelIsReady) {
  REQUIRE_SERVER_BINARY();
  ServerProcess server;
  std::string error;
  ASSERT_TRUE(server.Start({"--debug_delay_model_load_s=3"}, &error)) << error;
  auto health = grpc::health::v1::Health::NewStub(server.Channel());
  {
    grpc::ClientContext ctx;
    grpc::health::v1::HealthCheckRequest req;
    grpc::health::v1::HealthCheckResponse resp;
    ASSERT_TRUE(health->Check(&ctx, req, &resp).ok());
    EXPECT_EQ(resp.status(), grpc::health::v1::HealthCheckResponse::NOT_SERVING);
  }
  v1::PolicyInfo info;
  Client client(server.Channel());
  EXPECT_TRUE(StatusIs(client.Info(&info), grpc::StatusCode::UNAVAILABLE, "still loading"));
  EXPECT_EQ(ParsePrometheus(HttpGet(server.metrics_port(), "/metrics"))["stwam_model_ready"], 0);
  ASSERT_TRUE(server.WaitServing(seconds(120)));
  EXPECT_TRUE(client.Info(&info).ok());
  EXPECT_EQ(ParsePrometheus(HttpGet(server.metrics_port(), "/metrics"))["stwam_model_ready"], 1);
  EXPECT_EQ(server.Signal(SIGTERM, seconds(60)), 0);
}

TEST(ServerIntegrationLifecycle, SigtermDrainsInFlightWorkAndExitsZero) {
  REQUIRE_SERVER_BINARY();
  auto server = StartServer({"--max_queue_delay_ms=1000", "--max_batch_size=8"});
  ASSERT_NE(server, nullptr);
  Client client(server->Channel());
  constexpr int kN = 4;
  std::vector<std::string> ids(kN);
  for (auto& id : ids) id = client.MustCreate();
  // An idle stream is open too; the drain must close it.
  grpc::ClientContext stream_ctx;
  auto stream = client.stub()->StreamSession(&stream_ctx);
  std::vector<std::future<grpc::Status>> acts;
  std::vector<v1::ActionChunk> chunks(kN);
  for (int i = 0; i < kN; ++i) {
    acts.push_back(std::async(std::launch::async, [&, i] { return client.Act(ids[i], Obs(0, i), &chunks[i]); }));
  }
  // Wait until all four are queued (they wait up to 1 s for batch mates), then SIGTERM.
  bool queued = false;
  for (int i = 0; i < 200 && !queued; ++i) {
    queued = ParsePrometheus(HttpGet(server->metrics_port(), "/metrics"))["stwam_queue_depth"] == kN;
    if (!queued) std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  ASSERT_TRUE(queued) << "the queries never showed up in the queue";
  EXPECT_EQ(server->Signal(SIGTERM, seconds(60)), 0) << server->log();
  for (int i = 0; i < kN; ++i) {
    grpc::Status st = acts[i].get();
    EXPECT_TRUE(st.ok()) << i << ": " << st.error_message();
    EXPECT_EQ(chunks[i].actions_size(), 32 * 7);
  }
  v1::StreamResponse resp;
  EXPECT_FALSE(stream->Read(&resp));
  EXPECT_FALSE(stream->Finish().ok());
  EXPECT_NE(server->log().find("draining"), std::string::npos);
}

}  // namespace
}  // namespace stwam::server::testing
