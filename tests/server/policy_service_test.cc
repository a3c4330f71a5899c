// PolicyServiceImpl in-process: a real gRPC server on a loopback port, the FakeBackend model
// behind a real DynamicBatcher and SessionStore. Checks the handler frame (admission, statuses,
// metrics), the limits of ServiceOptions, the stwam.v1.Timings conversion and StreamSession with its
// outbox, including a drain.
#include "server/policy_service.h"

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <map>
#include <memory>
#include <string>
#include <thread>

#include "integration_util.h"
#include "server/dynamic_batcher.h"
#include "server/fake_backend.h"

namespace stwam::server::testing {
namespace {

ServiceOptions SmallLimits() {
  ServiceOptions o;
  o.max_client_name_bytes = 8;
  o.max_instruction_bytes = 16;
  o.max_frames_per_push = 2;
  return o;
}

// The service with its model side; Activate() makes it answer.
struct InProcessService {
  explicit InProcessService(ServiceOptions options = {}) : service(std::move(options), &metrics, nullptr) {
    grpc::ServerBuilder builder;
    int port = 0;
    builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port);
    builder.RegisterService(&service);
    server = builder.BuildAndStart();
    client = std::make_unique<Client>(
        grpc::CreateChannel("127.0.0.1:" + std::to_string(port), grpc::InsecureChannelCredentials()));
  }
  ~InProcessService() {
    service.BeginDrain();
    server->Shutdown();
    batcher.Stop();
  }

  void Activate() { service.Activate(ServiceBackend{&backend.config(), &sessions, &texts, &batcher, &decoder}); }

  static SessionStoreOptions StoreOptions() {
    SessionStoreOptions o;
    o.max_sessions = 2;
    return o;
  }
  static BatchingOptions Batching() {
    BatchingOptions o;
    o.max_batch_size = 1;
    return o;
  }

  FakeBackend backend;
  Metrics metrics;
  SessionStore sessions{StoreOptions()};
  TextCache texts{4, [this](const std::string& text) { return backend.EncodeInstruction(text); }};
  ObservationDecoder decoder{backend.config()};
  DynamicBatcher batcher{{&backend}, Batching()};
  PolicyServiceImpl service;
  std::unique_ptr<grpc::Server> server;
  std::unique_ptr<Client> client;
};

grpc::Status CreateNamed(Client* client, const std::string& client_name, std::string* id) {
  grpc::ClientContext ctx;
  client->Prepare(&ctx);
  v1::CreateSessionRequest req;
  req.set_instruction("pick");
  req.set_client_name(client_name);
  v1::CreateSessionResponse resp;
  grpc::Status st = client->stub()->CreateSession(&ctx, req, &resp);
  *id = resp.session_id();
  return st;
}

TEST(PolicyService, RefusesCallsUntilActivatedAndCountsThem) {
  InProcessService s;
  std::string id;
  EXPECT_TRUE(StatusIs(s.client->Create("pick", &id), grpc::StatusCode::UNAVAILABLE, "the model is still loading"));
  v1::PolicyInfo info;
  EXPECT_TRUE(StatusIs(s.client->Info(&info), grpc::StatusCode::UNAVAILABLE, "retry when health is SERVING"));
  s.Activate();
  ASSERT_TRUE(s.client->Info(&info).ok());
  EXPECT_EQ(info.api_version(), "stwam.v1");
  EXPECT_EQ(info.action_dim(), 7);
  EXPECT_EQ(info.max_sessions(), 2);
  EXPECT_EQ(info.history_offsets_size(), 4);
  const std::string text = s.metrics.Serialize();
  EXPECT_NE(text.find("stwam_requests_total{code=\"UNAVAILABLE\",rpc=\"CreateSession\"} 1"), std::string::npos);
  EXPECT_NE(text.find("stwam_requests_total{code=\"OK\",rpc=\"GetPolicyInfo\"} 1"), std::string::npos);
}

TEST(PolicyService, LimitsComeFromServiceOptions) {
  InProcessService s(SmallLimits());
  s.Activate();
  std::string id;
  EXPECT_TRUE(StatusIs(CreateNamed(s.client.get(), "123456789", &id), grpc::StatusCode::INVALID_ARGUMENT,
                       "client_name has 9 bytes, the limit is 8"));
  EXPECT_TRUE(StatusIs(s.client->Create(std::string(17, 'x'), &id), grpc::StatusCode::INVALID_ARGUMENT,
                       "instruction has 17 bytes, the limit is 16"));
  ASSERT_TRUE(CreateNamed(s.client.get(), "12345678", &id).ok());
  EXPECT_TRUE(StatusIs(s.client->Push(id, {Obs(0, 1), Obs(1, 1), Obs(2, 1)}), grpc::StatusCode::INVALID_ARGUMENT,
                       "frames has 3 entries, the limit is 2 per request (--max_frames_per_push)"));
  v1::PushFramesResponse pushed;
  ASSERT_TRUE(s.client->Push(id, {Obs(0, 1), Obs(1, 1)}, &pushed).ok());
  EXPECT_EQ(pushed.accepted(), 2);
  EXPECT_EQ(pushed.latest_step(), 1);
  std::string second, third;
  ASSERT_TRUE(s.client->Create("pick", &second).ok());
  EXPECT_TRUE(StatusIs(s.client->Create("pick", &third), grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "session limit of 2 reached (--max_sessions)"));
  EXPECT_EQ(s.sessions.size(), 2u);
  EXPECT_NE(s.metrics.Serialize().find("stwam_sessions_active 2"), std::string::npos);
}

TEST(PolicyService, DefaultClientNameLimitIs256Bytes) {
  InProcessService s;
  s.Activate();
  std::string id;
  EXPECT_TRUE(CreateNamed(s.client.get(), std::string(256, 'n'), &id).ok());
  EXPECT_TRUE(StatusIs(CreateNamed(s.client.get(), std::string(257, 'n'), &id), grpc::StatusCode::INVALID_ARGUMENT,
                       "client_name has 257 bytes, the limit is 256"));
}

TEST(PolicyService, ActConvertsTheStageTimingsAndSessionsFollowTheirLifecycle) {
  InProcessService s;
  s.Activate();
  const std::string a = s.client->MustCreate(), b = s.client->MustCreate();
  const v1::ActionChunk ca = s.client->MustAct(a, Obs(0, 1, 5));
  const v1::ActionChunk cb = s.client->MustAct(b, Obs(0, 1, 7));
  EXPECT_EQ(ca.session_id(), a);
  EXPECT_EQ(ca.step(), 0);
  EXPECT_EQ(ca.horizon(), 32);
  EXPECT_EQ(ca.action_dim(), 7);
  ASSERT_EQ(ca.actions_size(), 32 * 7);
  EXPECT_EQ(ca.noise_seed(), 5u);
  // FakeBackend: the same inputs give the same value everywhere, plus the seed.
  EXPECT_EQ(ca.actions(0), ca.actions(32 * 7 - 1));
  EXPECT_NEAR(cb.actions(0) - ca.actions(0), 2.0, 1e-2);
  ASSERT_EQ(ca.history_steps_size(), 4);
  for (int64_t step : ca.history_steps()) EXPECT_EQ(step, 0);
  EXPECT_EQ(ca.timings().inference_ms(), 1.0);  // FakeBackend's total.
  EXPECT_EQ(ca.timings().batch_size(), 1);
  EXPECT_GE(ca.timings().server_ms(), ca.timings().decode_ms());
  EXPECT_EQ(s.client->MustAct(a, Obs(5, 1)).history_steps(0), 0);  // Offset -24 clamps to the first frame.
  v1::ActionChunk chunk;
  EXPECT_TRUE(StatusIs(s.client->Act(a, Obs(2, 1), &chunk), grpc::StatusCode::FAILED_PRECONDITION,
                       "step 2 is before the session's latest step 5"));
  uint64_t episode = 0;
  ASSERT_TRUE(s.client->Reset(a, std::nullopt, &episode).ok());
  EXPECT_EQ(episode, 1u);
  ASSERT_TRUE(s.client->Close(a).ok());
  EXPECT_TRUE(StatusIs(s.client->Close(a), grpc::StatusCode::NOT_FOUND, "unknown session id"));
  EXPECT_TRUE(StatusIs(s.client->Reset(a, std::nullopt), grpc::StatusCode::NOT_FOUND, "unknown session id"));
  EXPECT_EQ(s.sessions.size(), 1u);
}

v1::StreamRequest StreamAct(uint64_t request_id, const std::string& session_id, const v1::Observation& obs) {
  v1::StreamRequest req;
  req.set_request_id(request_id);
  req.set_session_id(session_id);
  *req.mutable_act()->mutable_observation() = obs;
  return req;
}

TEST(PolicyService, StreamSessionAnswersEveryRequestByIdAndRecordsEach) {
  InProcessService s;
  s.Activate();
  const std::string id = s.client->MustCreate();
  grpc::ClientContext ctx;
  s.client->Prepare(&ctx);
  auto stream = s.client->stub()->StreamSession(&ctx);
  v1::StreamRequest req;
  req.set_request_id(1);
  req.mutable_frames()->set_session_id(id);
  *req.mutable_frames()->add_frames() = Obs(0, 1);
  ASSERT_TRUE(stream->Write(req));
  ASSERT_TRUE(stream->Write(StreamAct(2, id, Obs(1, 2, 3))));
  v1::StreamRequest empty;
  empty.set_request_id(3);
  ASSERT_TRUE(stream->Write(empty));
  ASSERT_TRUE(stream->Write(StreamAct(4, "no-such-session", Obs(2, 2))));
  stream->WritesDone();
  std::map<uint64_t, v1::StreamResponse> answers;
  for (v1::StreamResponse resp; stream->Read(&resp);) answers[resp.request_id()] = resp;
  ASSERT_TRUE(stream->Finish().ok());
  ASSERT_EQ(answers.size(), 4u);
  EXPECT_EQ(answers[1].frames().accepted(), 1);
  EXPECT_EQ(answers[1].frames().latest_step(), 0);
  ASSERT_TRUE(answers[2].has_chunk());
  EXPECT_EQ(answers[2].chunk().step(), 1);
  EXPECT_EQ(answers[2].chunk().noise_seed(), 3u);
  EXPECT_EQ(answers[2].chunk().history_steps(0), 0);  // The pushed frame.
  EXPECT_EQ(answers[3].error().code(), static_cast<int>(grpc::StatusCode::INVALID_ARGUMENT));
  EXPECT_EQ(answers[3].error().message(), "stream request 3 has neither frames nor act");
  EXPECT_EQ(answers[4].error().code(), static_cast<int>(grpc::StatusCode::NOT_FOUND));
  const std::string text = s.metrics.Serialize();
  for (const char* needle :
       {"stwam_requests_total{code=\"OK\",rpc=\"StreamSession/PushFrames\"} 1",
        "stwam_requests_total{code=\"OK\",rpc=\"StreamSession/Act\"} 1",
        "stwam_requests_total{code=\"NOT_FOUND\",rpc=\"StreamSession/Act\"} 1",
        "stwam_requests_total{code=\"OK\",rpc=\"StreamSession\"} 1", "stwam_stream_queued_responses 0"}) {
    EXPECT_NE(text.find(needle), std::string::npos) << needle << "\n" << text;
  }
}

TEST(PolicyService, DrainAnswersTheActInFlightThenClosesTheStream) {
  InProcessService s;
  s.Activate();
  const std::string id = s.client->MustCreate();
  grpc::ClientContext ctx;
  s.client->Prepare(&ctx);
  auto stream = s.client->stub()->StreamSession(&ctx);
  s.backend.BlockNext();
  ASSERT_TRUE(stream->Write(StreamAct(1, id, Obs(0, 1, 4))));
  s.backend.WaitUntilBlocked();
  s.service.BeginDrain();
  std::string other;
  EXPECT_TRUE(StatusIs(s.client->Create("pick", &other), grpc::StatusCode::UNAVAILABLE, "shutting down"));
  s.backend.Release();
  v1::StreamResponse resp;
  ASSERT_TRUE(stream->Read(&resp));
  EXPECT_EQ(resp.request_id(), 1u);
  ASSERT_TRUE(resp.has_chunk());
  EXPECT_EQ(resp.chunk().noise_seed(), 4u);
  EXPECT_FALSE(stream->Read(&resp));  // The server ended the call once the Act was answered.
  EXPECT_EQ(stream->Finish().error_code(), grpc::StatusCode::CANCELLED);
}

}  // namespace
}  // namespace stwam::server::testing
