// PolicyClient against an in-process fake PolicyService that records the metadata of every call:
// the session-affinity key (ClientOptions::affinity_header) and its life cycle.
#include "client/policy_client.h"

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <map>
#include <memory>
#include <mutex>
#include <set>
#include <string>
#include <vector>

namespace stwam::client {
namespace {

// One call as the server saw it: method and the value of the watched header ("" when absent).
struct Call {
  std::string method;
  std::string key;
  bool has_key;
};

// Answers every RPC of a session it created; a session id listed in `lose_once` answers NOT_FOUND
// once (as a replica that lost it would).
class FakeService final : public v1::PolicyService::Service {
 public:
  explicit FakeService(std::string header) : header_(std::move(header)) {}

  std::vector<Call> calls() {
    std::lock_guard<std::mutex> lock(mu_);
    return calls_;
  }
  void LoseOnce(const std::string& session_id) {
    std::lock_guard<std::mutex> lock(mu_);
    lose_once_.insert(session_id);
  }

  grpc::Status GetPolicyInfo(grpc::ServerContext* ctx, const v1::GetPolicyInfoRequest*, v1::PolicyInfo* info) override {
    Record(ctx, "GetPolicyInfo");
    info->set_model_name("fake");
    return grpc::Status::OK;
  }
  grpc::Status CreateSession(grpc::ServerContext* ctx, const v1::CreateSessionRequest*,
                             v1::CreateSessionResponse* resp) override {
    Record(ctx, "CreateSession");
    std::lock_guard<std::mutex> lock(mu_);
    resp->set_session_id("s" + std::to_string(++sessions_));
    return grpc::Status::OK;
  }
  grpc::Status ResetSession(grpc::ServerContext* ctx, const v1::ResetSessionRequest* req,
                            v1::ResetSessionResponse* resp) override {
    Record(ctx, "ResetSession");
    resp->set_episode(1);
    return Known(req->session_id());
  }
  grpc::Status CloseSession(grpc::ServerContext* ctx, const v1::CloseSessionRequest* req,
                            v1::CloseSessionResponse*) override {
    Record(ctx, "CloseSession");
    return Known(req->session_id());
  }
  grpc::Status PushFrames(grpc::ServerContext* ctx, const v1::PushFramesRequest* req,
                          v1::PushFramesResponse*) override {
    Record(ctx, "PushFrames");
    return Known(req->session_id());
  }
  grpc::Status Act(grpc::ServerContext* ctx, const v1::ActRequest* req, v1::ActionChunk*) override {
    Record(ctx, "Act");
    return Known(req->session_id());
  }
  grpc::Status StreamSession(grpc::ServerContext* ctx,
                             grpc::ServerReaderWriter<v1::StreamResponse, v1::StreamRequest>* stream) override {
    Record(ctx, "StreamSession");
    v1::StreamRequest req;
    while (stream->Read(&req)) {
      v1::StreamResponse resp;
      resp.set_request_id(req.request_id());
      resp.mutable_chunk();
      stream->Write(resp);
    }
    return grpc::Status::OK;
  }

 private:
  void Record(grpc::ServerContext* ctx, const std::string& method) {
    const auto& md = ctx->client_metadata();
    auto it = md.find(header_);
    std::lock_guard<std::mutex> lock(mu_);
    calls_.push_back({method, it == md.end() ? "" : std::string(it->second.data(), it->second.size()), it != md.end()});
  }
  grpc::Status Known(const std::string& id) {
    std::lock_guard<std::mutex> lock(mu_);
    if (lose_once_.erase(id) > 0) return grpc::Status(grpc::StatusCode::NOT_FOUND, "unknown session");
    return grpc::Status::OK;
  }

  const std::string header_;
  std::mutex mu_;
  std::vector<Call> calls_;
  std::set<std::string> lose_once_;
  int sessions_ = 0;
};

class PolicyClientAffinity : public ::testing::Test {
 protected:
  // Starts the fake watching `header` (the server side name) and connects with `options`.
  void Start(const std::string& header, ClientOptions options) {
    service_ = std::make_unique<FakeService>(header);
    grpc::ServerBuilder builder;
    builder.RegisterService(service_.get());
    server_ = builder.BuildAndStart();
    ASSERT_NE(server_, nullptr);
    auto client = PolicyClient::ConnectChannel(server_->InProcessChannel(grpc::ChannelArguments()), options);
    ASSERT_TRUE(client.ok()) << client.status();
    client_ = std::move(*client);
  }
  void TearDown() override {
    client_.reset();
    if (server_) server_->Shutdown();
  }

  std::unique_ptr<FakeService> service_;
  std::unique_ptr<grpc::Server> server_;
  std::unique_ptr<PolicyClient> client_;
};

bool IsLowerHex32(const std::string& s) {
  if (s.size() != 32) return false;
  for (char c : s) {
    if (!((c >= '0' && c <= '9') || (c >= 'a' && c <= 'f'))) return false;
  }
  return true;
}

TEST(AffinityKey, Is32LowercaseHexAndFreshEachTime) {
  std::set<std::string> keys;
  for (int i = 0; i < 100; ++i) {
    const std::string k = NewAffinityKey();
    EXPECT_TRUE(IsLowerHex32(k)) << k;
    keys.insert(k);
  }
  EXPECT_EQ(keys.size(), 100u);  // 128 random bits: a repeat would be a broken generator.
}

TEST(AffinityKey, HeaderNamesAreChecked) {
  EXPECT_TRUE(ValidateAffinityHeader("").ok());
  EXPECT_TRUE(ValidateAffinityHeader("x-stwam-session").ok());
  EXPECT_TRUE(ValidateAffinityHeader("x-route_key.v2").ok());
  for (const char* bad : {"X-Stwam-Session", "x stwam", ":authority", "grpc-timeout", "x-key-bin", "authorization"}) {
    const absl::Status st = ValidateAffinityHeader(bad);
    EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument) << bad;
  }
  ClientOptions o;
  EXPECT_EQ(o.affinity_header, "x-stwam-session");
  o.affinity_header = "X-Upper";
  EXPECT_EQ(PolicyClient::Connect(o).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST_F(PolicyClientAffinity, EverySessionCallCarriesTheSessionsKey) {
  Start("x-stwam-session", ClientOptions());
  auto a = client_->CreateSession("open the drawer");
  ASSERT_TRUE(a.ok()) << a.status();
  auto b = client_->CreateSession("push the puck");
  ASSERT_TRUE(b.ok()) << b.status();
  const std::string ka = (*a)->affinity_key(), kb = (*b)->affinity_key();
  EXPECT_TRUE(IsLowerHex32(ka)) << ka;
  EXPECT_TRUE(IsLowerHex32(kb)) << kb;
  EXPECT_NE(ka, kb);

  v1::Observation obs;
  obs.set_step(1);
  ASSERT_TRUE((*a)->PushFrames({obs}).ok());
  obs.set_step(2);
  ASSERT_TRUE((*a)->Act(obs).ok());
  ASSERT_TRUE((*a)->Reset().ok());
  {
    auto stream = (*a)->OpenStream();
    ASSERT_TRUE(stream.ok()) << stream.status();
    auto chunk = (*stream)->SendAct(obs).get();
    ASSERT_TRUE(chunk.ok()) << chunk.status();
    ASSERT_TRUE((*stream)->Finish().ok());
  }
  ASSERT_TRUE((*a)->Close().ok());
  ASSERT_TRUE((*b)->Act(obs).ok());
  b->reset();  // The destructor closes the session, with its key.

  const std::vector<Call> calls = service_->calls();
  std::vector<std::string> methods_a, methods_b;
  for (const Call& c : calls) {
    if (c.method == "GetPolicyInfo") {
      EXPECT_FALSE(c.has_key);  // Not bound to a session: any replica answers it.
    } else if (c.key == ka) {
      methods_a.push_back(c.method);
    } else if (c.key == kb) {
      methods_b.push_back(c.method);
    } else {
      ADD_FAILURE() << c.method << " carried key '" << c.key << "'";
    }
  }
  EXPECT_EQ(methods_a, (std::vector<std::string>{"CreateSession", "PushFrames", "Act", "ResetSession", "StreamSession",
                                                 "CloseSession"}));
  EXPECT_EQ(methods_b, (std::vector<std::string>{"CreateSession", "Act", "CloseSession"}));
}

TEST_F(PolicyClientAffinity, ARecreatedSessionDrawsANewKey) {
  Start("x-stwam-session", ClientOptions());
  auto s = client_->CreateSession("open the drawer");
  ASSERT_TRUE(s.ok()) << s.status();
  const std::string first_key = (*s)->affinity_key();
  const std::string first_id = (*s)->id();
  service_->LoseOnce(first_id);
  v1::Observation obs;
  ASSERT_TRUE((*s)->Act(obs).ok());
  EXPECT_EQ((*s)->reopened(), 1);
  EXPECT_NE((*s)->id(), first_id);
  const std::string second_key = (*s)->affinity_key();
  EXPECT_TRUE(IsLowerHex32(second_key)) << second_key;
  EXPECT_NE(second_key, first_key);

  // Act (lost) under the old key; CreateSession and the repeated Act under the new one.
  std::vector<std::pair<std::string, std::string>> seen;
  for (const Call& c : service_->calls()) {
    if (c.method != "GetPolicyInfo") seen.emplace_back(c.method, c.key);
  }
  const std::vector<std::pair<std::string, std::string>> expected = {
      {"CreateSession", first_key}, {"Act", first_key}, {"CreateSession", second_key}, {"Act", second_key}};
  EXPECT_EQ(seen, expected);
}

TEST_F(PolicyClientAffinity, CustomHeaderName) {
  ClientOptions o;
  o.affinity_header = "x-route";
  Start("x-route", o);
  auto s = client_->CreateSession("open the drawer");
  ASSERT_TRUE(s.ok()) << s.status();
  const std::vector<Call> calls = service_->calls();
  ASSERT_EQ(calls.size(), 2u);
  EXPECT_EQ(calls[1].method, "CreateSession");
  EXPECT_TRUE(calls[1].has_key);
  EXPECT_EQ(calls[1].key, (*s)->affinity_key());
}

TEST_F(PolicyClientAffinity, EmptyHeaderSendsNoKey) {
  ClientOptions o;
  o.affinity_header = "";
  Start("x-stwam-session", o);
  auto s = client_->CreateSession("open the drawer");
  ASSERT_TRUE(s.ok()) << s.status();
  EXPECT_EQ((*s)->affinity_key(), "");
  v1::Observation obs;
  ASSERT_TRUE((*s)->Act(obs).ok());
  ASSERT_TRUE((*s)->Close().ok());
  const std::vector<Call> calls = service_->calls();
  EXPECT_EQ(calls.size(), 4u);  // GetPolicyInfo, CreateSession, Act, CloseSession.
  for (const Call& c : calls) EXPECT_FALSE(c.has_key) << c.method;
}

}  // namespace
}  // namespace stwam::client
