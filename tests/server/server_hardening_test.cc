// Hardening against a real `stwam-server --preset tiny` process: sessions bound to the
// authenticated identity, size limits, certificates that must be refused, and injected faults
// (a model that throws, clients that vanish or stop reading, SIGTERM under load).
#include <gtest/gtest.h>
#include <signal.h>

#include <atomic>
#include <cstdio>
#include <fstream>
#include <future>
#include <map>
#include <thread>

#include "integration_util.h"
#include "server_process.h"

namespace stwam::server::testing {
namespace {

using std::chrono::milliseconds;

// ---------------------------------------------------------------------------------------------
// Identity and limits.

TEST(ServerIntegrationSecurity, SessionsAreBoundToTheTokenIdentity) {
  REQUIRE_SERVER_BINARY();
  TempDir dir;
  const std::string tokens = dir.File("tokens");
  std::ofstream(tokens) << "alice alice-token-0123456789abcdef\nbob bob-token-0123456789abcdef\n";
  auto server = StartServer({"--auth_token_file=" + tokens, "--max_sessions_per_identity=2"});
  ASSERT_NE(server, nullptr);
  Client alice(server->Channel(), "alice-token-0123456789abcdef");
  Client bob(server->Channel(), "bob-token-0123456789abcdef");
  const std::string id = alice.MustCreate();
  ASSERT_FALSE(id.empty());

  // Bob holds Alice's session id: every RPC answers as for an unknown id, and nothing changes.
  v1::ActionChunk chunk;
  EXPECT_TRUE(StatusIs(bob.Act(id, Obs(0, 1), &chunk), grpc::StatusCode::NOT_FOUND, "unknown session id"));
  EXPECT_TRUE(StatusIs(bob.Push(id, {Obs(0, 1)}), grpc::StatusCode::NOT_FOUND, "unknown session id"));
  EXPECT_TRUE(StatusIs(bob.Reset(id, "drive it elsewhere"), grpc::StatusCode::NOT_FOUND, "unknown session id"));
  EXPECT_TRUE(StatusIs(bob.Close(id), grpc::StatusCode::NOT_FOUND, "unknown session id"));
  {
    grpc::ClientContext ctx;
    bob.Prepare(&ctx);
    auto stream = bob.stub()->StreamSession(&ctx);
    v1::StreamRequest req;
    req.set_request_id(7);
    req.set_session_id(id);
    *req.mutable_act()->mutable_observation() = Obs(0, 1);
    ASSERT_TRUE(stream->Write(req));
    v1::StreamResponse resp;
    ASSERT_TRUE(stream->Read(&resp));
    EXPECT_EQ(resp.request_id(), 7u);
    EXPECT_EQ(resp.error().code(), grpc::StatusCode::NOT_FOUND);
    stream->WritesDone();
    EXPECT_TRUE(stream->Finish().ok());
  }
  // Alice's session is untouched: her first Act is step 0 of episode 0.
  chunk = alice.MustAct(id, Obs(0, 1));
  EXPECT_EQ(chunk.episode(), 0u);
  EXPECT_EQ(chunk.step(), 0);

  // Per-identity limit: Alice may hold two sessions, Bob still gets his own.
  alice.MustCreate();
  std::string third;
  EXPECT_TRUE(StatusIs(alice.Create("one more", &third), grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "identity 'alice' has 2 open sessions, the limit is 2"));
  const std::string bobs = bob.MustCreate();
  EXPECT_TRUE(bob.Act(bobs, Obs(0, 2), &chunk).ok());
  EXPECT_TRUE(alice.Close(id).ok());
  EXPECT_FALSE(alice.MustCreate().empty());  // Closing freed a slot.
  EXPECT_EQ(server->Signal(SIGTERM, seconds(60)), 0);
}

TEST(ServerIntegrationSecurity, SizeLimitsNameTheFieldAndTheLimit) {
  REQUIRE_SERVER_BINARY();
  auto server = StartServer({"--max_frames_per_push=4", "--max_message_mb=1"});
  ASSERT_NE(server, nullptr);
  Client client(server->Channel());
  const std::string id = client.MustCreate();
  std::vector<v1::Observation> frames;
  for (int i = 0; i < 5; ++i) frames.push_back(Obs(i, i));
  EXPECT_TRUE(StatusIs(client.Push(id, frames), grpc::StatusCode::INVALID_ARGUMENT,
                       "frames has 5 entries, the limit is 4 per request (--max_frames_per_push)"));
  frames.pop_back();
  EXPECT_TRUE(client.Push(id, frames).ok());
  std::string other;
  EXPECT_TRUE(StatusIs(client.Create(std::string(5000, 'x'), &other), grpc::StatusCode::INVALID_ARGUMENT,
                       "instruction has 5000 bytes, the limit is 4096"));
  // Declared image sizes far beyond any camera are refused before anything is decoded or allocated.
  v1::Observation huge = Obs(10, 1);
  huge.mutable_images(0)->set_width(1 << 30);
  huge.mutable_images(0)->set_height(1 << 30);
  v1::ActionChunk chunk;
  grpc::Status st = client.Act(id, huge, &chunk);
  EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << st.error_message();
  EXPECT_NE(st.error_message().find("front"), std::string::npos) << st.error_message();
  // A message over --max_message_mb.
  v1::Observation big = Obs(11, 1);
  big.mutable_images(0)->set_data(std::string(2 << 20, 'a'));
  EXPECT_EQ(client.Act(id, big, &chunk).error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_TRUE(client.Act(id, Obs(12, 1), &chunk).ok());  // The session is still fine.
  EXPECT_EQ(server->Signal(SIGTERM, seconds(60)), 0);
}

// Every open StreamSession holds one handler thread; --max_threads bounds them. Beyond the quota the
// server answers new calls at once with RESOURCE_EXHAUSTED instead of starting more threads, and it
// serves again as soon as streams close.
TEST(ServerIntegrationSecurity, ThreadQuotaRefusesCallsBeyondItAndRecovers) {
  REQUIRE_SERVER_BINARY();
  auto server = StartServer({"--max_threads=6"});
  ASSERT_NE(server, nullptr);
  Client client(server->Channel());
  const std::string id = client.MustCreate();
  struct OpenStream {
    grpc::ClientContext ctx;
    std::unique_ptr<grpc::ClientReaderWriter<v1::StreamRequest, v1::StreamResponse>> stream;
  };
  std::vector<std::unique_ptr<OpenStream>> open;
  grpc::Status refused;
  for (int i = 0; i < 16 && refused.ok(); ++i) {
    auto s = std::make_unique<OpenStream>();
    s->ctx.set_deadline(std::chrono::system_clock::now() + seconds(30));
    s->stream = client.stub()->StreamSession(&s->ctx);
    v1::StreamRequest req;
    req.set_request_id(1);
    req.mutable_frames()->set_session_id(id);
    v1::StreamResponse resp;
    if (s->stream->Write(req) && s->stream->Read(&resp)) {
      open.push_back(std::move(s));  // Served: its handler thread stays in Read until we close it.
    } else {
      refused = s->stream->Finish();
    }
  }
  std::printf("thread quota 6: %zu streams held open, the next one got %d (%s)\n", open.size(),
              static_cast<int>(refused.error_code()), refused.error_message().c_str());
  EXPECT_GE(open.size(), 1u);
  EXPECT_LT(open.size(), 6u);  // Fewer than the quota: gRPC's own pollers count against it too.
  EXPECT_EQ(refused.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
  // A unary call is refused the same way while the threads are taken.
  v1::ActionChunk chunk;
  EXPECT_EQ(client.Act(id, Obs(0, 1), &chunk).error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
  for (auto& s : open) {
    s->stream->WritesDone();
    EXPECT_TRUE(s->stream->Finish().ok());
  }
  // Threads are back: calls succeed again (the quota is released as the handlers return).
  grpc::Status st;
  for (int i = 0; i < 50; ++i) {
    st = client.Act(id, Obs(1, 1), &chunk);
    if (st.ok()) break;
    std::this_thread::sleep_for(milliseconds(100));
  }
  EXPECT_TRUE(st.ok()) << st.error_message();
  EXPECT_EQ(server->Signal(SIGTERM, seconds(60)), 0);
}

TEST(ServerIntegrationSecurity, MutualTlsIdentityExpiredAndForeignCertificates) {
  REQUIRE_SERVER_BINARY();
  auto pki = MakePki();
  if (!pki->ok) GTEST_SKIP() << "openssl could not make test certificates";
  {
    auto server = StartServer({"--tls_cert=" + pki->File("server.pem"), "--tls_key=" + pki->File("server.key"),
                               "--tls_client_ca=" + pki->File("ca.pem")},
                              Tls(*pki, "ca", "client"));
    ASSERT_NE(server, nullptr);
    EXPECT_TRUE(InfoOk(*server, Tls(*pki, "ca", "client")));
    EXPECT_FALSE(InfoOk(*server, Tls(*pki, "ca", "expired_client")));  // Expired yesterday.
    EXPECT_FALSE(InfoOk(*server, Tls(*pki, "ca", "rogue")));           // Signed by another CA.
    EXPECT_FALSE(InfoOk(*server, Tls(*pki, "other_ca", "client")));    // Client distrusts the server.
    // The certificate's common name is the identity: "client2" cannot use "client"'s session.
    Client first(server->Channel(Tls(*pki, "ca", "client")));
    Client second(server->Channel(Tls(*pki, "ca", "client2")));
    const std::string id = first.MustCreate();
    v1::ActionChunk chunk;
    EXPECT_TRUE(StatusIs(second.Act(id, Obs(0, 1), &chunk), grpc::StatusCode::NOT_FOUND, "unknown session id"));
    EXPECT_TRUE(first.Act(id, Obs(0, 1), &chunk).ok());
    EXPECT_NE(server->log().find("of identity 'cn:client'"), std::string::npos) << server->log();
    EXPECT_EQ(server->Signal(SIGTERM, seconds(60)), 0);
  }
  {
    // A server whose own certificate has expired is refused by clients.
    ServerProcess server;
    std::string error;
    ASSERT_TRUE(server.Start(
        {"--tls_cert=" + pki->File("expired_server.pem"), "--tls_key=" + pki->File("expired_server.key")}, &error))
        << error;
    // Wait for the model through the log (health would need a TLS handshake that must fail).
    for (int i = 0; i < 1200 && server.log().find("SERVING (") == std::string::npos; ++i) {
      std::this_thread::sleep_for(milliseconds(100));
    }
    ASSERT_NE(server.log().find("SERVING ("), std::string::npos) << server.log();
    EXPECT_FALSE(InfoOk(server, Tls(*pki, "ca")));
    EXPECT_EQ(server.Signal(SIGTERM, seconds(60)), 0);
  }
}

// ---------------------------------------------------------------------------------------------
// Faults.

TEST(ServerIntegrationFaults, ModelExceptionFailsOnlyThatBatch) {
  REQUIRE_SERVER_BINARY();
  auto server = StartServer({"--debug_fail_every_n_batches=3", "--max_queue_delay_ms=1"});
  ASSERT_NE(server, nullptr);
  Client client(server->Channel());
  const std::string a = client.MustCreate(), b = client.MustCreate("push the puck");
  // Model calls 1, 2, 4, 5 succeed; 3 and 6 throw inside the worker.
  std::vector<grpc::StatusCode> codes;
  for (int i = 0; i < 6; ++i) {
    v1::ActionChunk chunk;
    grpc::Status st = client.Act(i % 2 ? b : a, Obs(i, i), &chunk);
    codes.push_back(st.error_code());
    if (st.ok()) {
      EXPECT_EQ(chunk.actions_size(), 32 * 7);
    } else {
      EXPECT_TRUE(StatusIs(st, grpc::StatusCode::INTERNAL, "injected model fault")) << i;
    }
  }
  using C = grpc::StatusCode;
  EXPECT_EQ(codes, (std::vector<C>{C::OK, C::OK, C::INTERNAL, C::OK, C::OK, C::INTERNAL}));
  v1::PolicyInfo info;
  EXPECT_TRUE(client.Info(&info).ok());
  const auto m = ParsePrometheus(HttpGet(server->metrics_port(), "/metrics"));
  EXPECT_EQ(m.at("stwam_requests_total{code=\"INTERNAL\",rpc=\"Act\"}"), 2);
  EXPECT_EQ(m.at("stwam_requests_total{code=\"OK\",rpc=\"Act\"}"), 4);
  EXPECT_EQ(server->Signal(SIGTERM, seconds(60)), 0);
}

TEST(ServerIntegrationFaults, ClientVanishingMidStreamKeepsItsSessionUntilIdleEviction) {
  REQUIRE_SERVER_BINARY();
  // The long queue delay keeps the query queued while its client disappears.
  auto server = StartServer({"--max_queue_delay_ms=1500", "--session_idle_timeout_s=3"});
  ASSERT_NE(server, nullptr);
  Client client(server->Channel());
  const std::string id = client.MustCreate();
  {
    grpc::ClientContext ctx;
    auto stream = client.stub()->StreamSession(&ctx);
    v1::StreamRequest req;
    req.set_request_id(1);
    req.set_session_id(id);
    *req.mutable_act()->mutable_observation() = Obs(0, 1);
    ASSERT_TRUE(stream->Write(req));
    std::this_thread::sleep_for(milliseconds(300));
    ctx.TryCancel();  // The robot's process dies.
    stream->Finish();
  }
  std::map<std::string, double> m;
  for (int i = 0; i < 100; ++i) {
    m = ParsePrometheus(HttpGet(server->metrics_port(), "/metrics"));
    if (m["stwam_requests_total{code=\"CANCELLED\",rpc=\"StreamSession/Act\"}"] >= 1) break;
    std::this_thread::sleep_for(milliseconds(100));
  }
  EXPECT_EQ(m["stwam_requests_total{code=\"CANCELLED\",rpc=\"StreamSession/Act\"}"], 1);
  EXPECT_EQ(m["stwam_batch_size_count"], 0);  // Its query never reached the model.
  // The robot reconnects with the same session id and goes on.
  v1::ActionChunk chunk = client.MustAct(id, Obs(1, 1));
  EXPECT_EQ(chunk.step(), 1);
  // Then it vanishes for good: the session is evicted after the idle timeout.
  grpc::Status st;
  for (int i = 0; i < 100; ++i) {
    std::this_thread::sleep_for(milliseconds(200));
    v1::PolicyInfo info;
    ASSERT_TRUE(client.Info(&info).ok());
    if (ParsePrometheus(HttpGet(server->metrics_port(), "/metrics"))["stwam_sessions_active"] == 0) break;
  }
  EXPECT_TRUE(StatusIs(client.Act(id, Obs(2, 1), &chunk), grpc::StatusCode::NOT_FOUND, "unknown session id"));
  EXPECT_EQ(server->Signal(SIGTERM, seconds(60)), 0);
}

TEST(ServerIntegrationFaults, SlowStreamConsumerHoldsABoundedBacklogAndDoesNotBlockOthers) {
  REQUIRE_SERVER_BINARY();
  auto server = StartServer({"--max_queue_delay_ms=1"});
  ASSERT_NE(server, nullptr);
  // The slow robot's channel announces a small receive window (no BDP growth), so HTTP/2 flow control
  // stops the server's writes after a few kilobytes instead of megabytes of transport buffering.
  grpc::ChannelArguments args;
  args.SetInt(GRPC_ARG_HTTP2_BDP_PROBE, 0);
  args.SetInt(GRPC_ARG_HTTP2_STREAM_LOOKAHEAD_BYTES, 1024);
  Client slow(grpc::CreateCustomChannel(server->address(), grpc::InsecureChannelCredentials(), args));
  Client other(server->Channel());
  const std::string slow_id = slow.MustCreate(), other_id = other.MustCreate();
  // The slow client writes many requests and reads nothing for a while.
  constexpr int kRequests = 20000;
  grpc::ClientContext ctx;
  auto stream = slow.stub()->StreamSession(&ctx);
  std::atomic<int> sent{0};
  std::thread writer([&] {
    for (int i = 1; i <= kRequests; ++i) {
      v1::StreamRequest req;
      req.set_request_id(static_cast<uint64_t>(i));
      req.mutable_frames()->set_session_id(slow_id);  // No frames: a cheap request, a small answer.
      if (!stream->Write(req)) return;
      sent.store(i);
    }
    stream->WritesDone();
  });
  // Wait until the writer is stuck (flow control pushed back through the server) or done.
  int last = -1;
  for (int i = 0; i < 100 && sent.load() != last; ++i) {
    last = sent.load();
    std::this_thread::sleep_for(milliseconds(300));
  }
  const int written_before_reading = sent.load();
  const double queued = ParsePrometheus(HttpGet(server->metrics_port(), "/metrics"))["stwam_stream_queued_responses"];
  std::printf("slow consumer: %d of %d requests written before reading anything; %.0f answers queued in the server\n",
              written_before_reading, kRequests, queued);
  // The server's writer is stalled by flow control and its reader stopped at the backlog bound: exactly
  // 64 answers wait. (The client's small requests themselves fit the server transport's receive window,
  // so the client's writes need not block.)
  EXPECT_EQ(queued, 64);
  // Meanwhile another robot is served normally.
  for (int i = 0; i < 3; ++i) {
    v1::ActionChunk chunk;
    grpc::Status st = other.Act(other_id, Obs(i, i), &chunk);
    EXPECT_TRUE(st.ok()) << st.error_message();
  }
  // Now it reads: every answer arrives, in order, none lost.
  v1::StreamResponse resp;
  uint64_t expected = 1;
  while (stream->Read(&resp)) {
    ASSERT_EQ(resp.request_id(), expected);
    ASSERT_FALSE(resp.has_error()) << resp.error().message();
    ++expected;
  }
  writer.join();
  EXPECT_EQ(expected - 1, static_cast<uint64_t>(kRequests));
  EXPECT_TRUE(stream->Finish().ok());
  EXPECT_EQ(ParsePrometheus(HttpGet(server->metrics_port(), "/metrics"))["stwam_stream_queued_responses"], 0);
  EXPECT_EQ(server->Signal(SIGTERM, seconds(60)), 0);
}

TEST(ServerIntegrationFaults, SigtermUnderLoadFinishesInFlightWorkAndRefusesNewCalls) {
  REQUIRE_SERVER_BINARY();
  // Batches wait 500 ms for more queries than there are clients, so every client's Act sits in the
  // queue most of the time, and the signal can land while all eight are in flight.
  auto server = StartServer({"--max_batch_size=16", "--max_queue_delay_ms=500"});
  ASSERT_NE(server, nullptr);
  constexpr int kClients = 8;
  std::atomic<bool> stop{false};
  std::atomic<int> ok_before{0};
  std::atomic<bool> signalled{false};
  // Per client: status code -> count, for calls begun before and after the signal was sent.
  std::vector<std::map<int, int>> before(kClients), after(kClients);
  std::vector<std::thread> threads;
  for (int c = 0; c < kClients; ++c) {
    threads.emplace_back([&, c] {
      Client client(server->Channel());
      std::string id;
      if (!client.Create("push the puck", &id).ok()) return;
      for (int step = 0; !stop.load(); ++step) {
        const bool began_after = signalled.load();
        v1::ActionChunk chunk;
        grpc::Status st = client.Act(id, Obs(step, c), &chunk);
        ++(began_after ? after : before)[c][st.error_code()];
        if (st.ok()) {
          EXPECT_EQ(chunk.actions_size(), 32 * 7);
          if (!began_after) ++ok_before;
        } else {
          std::this_thread::sleep_for(milliseconds(50));
        }
      }
    });
  }
  for (int i = 0; i < 600 && ok_before.load() < 3 * kClients; ++i) std::this_thread::sleep_for(milliseconds(100));
  // Signal once the batcher holds every client's next Act.
  double depth = 0;
  for (int i = 0; i < 1000 && depth != kClients; ++i) {
    depth = ParsePrometheus(HttpGet(server->metrics_port(), "/metrics"))["stwam_queue_depth"];
    if (depth != kClients) std::this_thread::sleep_for(milliseconds(5));
  }
  EXPECT_EQ(depth, kClients) << "the clients' Acts never all sat in the batcher";
  signalled.store(true);
  EXPECT_EQ(server->Signal(SIGTERM, seconds(60)), 0) << server->log();
  std::this_thread::sleep_for(milliseconds(500));  // Calls after the exit must fail cleanly too.
  stop.store(true);
  for (auto& t : threads) t.join();
  int ok = 0, unavailable = 0, cancelled = 0;
  for (int c = 0; c < kClients; ++c) {
    // Every call begun before the signal was queued when it came, and finishes: a drain that cut work
    // off would show UNAVAILABLE or CANCELLED here.
    for (const auto& [code, n] : before[c]) {
      EXPECT_EQ(code, grpc::StatusCode::OK) << "client " << c << ": " << n << " calls begun before the signal";
      ok += n;
    }
    // New calls are refused. gRPC itself cancels a call that reaches the transport between the start of
    // its shutdown and the client reading the GOAWAY (the client library retries CANCELLED like
    // UNAVAILABLE); that is at most the one call a client sends in that window.
    for (const auto& [code, n] : after[c]) {
      const bool racing = code == grpc::StatusCode::CANCELLED && n == 1;
      EXPECT_TRUE(code == grpc::StatusCode::OK || code == grpc::StatusCode::UNAVAILABLE || racing)
          << "client " << c << ": status code " << code << " seen " << n << " times for calls begun after the signal";
      (code == grpc::StatusCode::OK ? ok : code == grpc::StatusCode::UNAVAILABLE ? unavailable : cancelled) += n;
    }
  }
  std::printf("SIGTERM with %d clients in flight: %d OK, %d UNAVAILABLE, %d CANCELLED by gRPC's shutdown\n", kClients,
              ok, unavailable, cancelled);
  EXPECT_GE(ok, 4 * kClients);  // Three rounds before the signal and the one it interrupted.
  EXPECT_GE(unavailable, kClients);
  EXPECT_NE(server->log().find("drained in"), std::string::npos);
  if (HasFailure()) std::printf("server log:\n%s\n", server->log().c_str());
}

}  // namespace
}  // namespace stwam::server::testing
