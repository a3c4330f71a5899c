// The stwam.v1.PolicyService implementation (synchronous gRPC API). Torch-free: it validates and
// decodes requests, keeps sessions, and hands queries to the Scheduler.
#pragma once

#include <atomic>
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <random>
#include <set>
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "model/config.h"
#include "server/auth.h"
#include "server/metrics.h"
#include "server/observation.h"
#include "server/scheduler.h"
#include "server/session_store.h"
#include "server/shared_cache.h"
#include "stwam/v1/policy.grpc.pb.h"

namespace stwam::server {

using TextCache = SharedCache<TextContext>;

// What GetPolicyInfo reports beyond the model config, and the limits on what a client sends. A
// request over a limit gets INVALID_ARGUMENT naming the field and the limit.
struct ServiceOptions {
  std::string device = "cpu";
  std::string dtype = "float32";
  int max_batch_size = 8;
  int64_t max_message_bytes = 64 << 20;
  size_t max_instruction_bytes = 4096;
  size_t max_client_name_bytes = 256;
  int max_frames_per_push = 64;
  // Responses a StreamSession may queue for a client that does not read them; beyond, the server
  // stops reading that stream's requests (flow control pushes back on the client).
  size_t max_stream_backlog = 64;
};

// What the RPCs need once the model is up. Not owned; must outlive the service.
struct ServiceBackend {
  const ModelConfig* config = nullptr;
  SessionStore* sessions = nullptr;
  TextCache* texts = nullptr;
  Scheduler* scheduler = nullptr;
  const ObservationDecoder* decoder = nullptr;
};

class StreamOutbox;

// Every RPC admits the caller (authentication, readiness, drain), runs, and records its outcome in
// the metrics and the log. Thread-safe: gRPC calls the handlers from many threads.
class PolicyServiceImpl final : public v1::PolicyService::Service {
 public:
  // `metrics` and `auth` may be null (no metrics, no authentication); not owned.
  PolicyServiceImpl(ServiceOptions options, Metrics* metrics, const TokenAuthenticator* auth);
  ~PolicyServiceImpl() override;

  // Makes the service answer (before: UNAVAILABLE "model is loading"). Call once.
  void Activate(ServiceBackend backend);

  // Shutdown, step 1: new calls and stream messages get UNAVAILABLE; queries already accepted run to
  // completion; each open stream is closed once its queries have been answered.
  void BeginDrain();

  grpc::Status GetPolicyInfo(grpc::ServerContext* ctx, const v1::GetPolicyInfoRequest* req,
                             v1::PolicyInfo* resp) override;
  grpc::Status CreateSession(grpc::ServerContext* ctx, const v1::CreateSessionRequest* req,
                             v1::CreateSessionResponse* resp) override;
  grpc::Status ResetSession(grpc::ServerContext* ctx, const v1::ResetSessionRequest* req,
                            v1::ResetSessionResponse* resp) override;
  grpc::Status CloseSession(grpc::ServerContext* ctx, const v1::CloseSessionRequest* req,
                            v1::CloseSessionResponse* resp) override;
  grpc::Status PushFrames(grpc::ServerContext* ctx, const v1::PushFramesRequest* req,
                          v1::PushFramesResponse* resp) override;
  grpc::Status Act(grpc::ServerContext* ctx, const v1::ActRequest* req, v1::ActionChunk* resp) override;
  // Defined in stream_session.cc, next to the outbox that sends its answers.
  grpc::Status StreamSession(grpc::ServerContext* ctx,
                             grpc::ServerReaderWriter<v1::StreamResponse, v1::StreamRequest>* stream) override;

 private:
  using ActDone = std::function<void(absl::StatusOr<v1::ActionChunk>)>;
  using Handler = std::function<absl::Status(const std::string& identity, Clock::time_point start)>;

  // The frame of every RPC: Admit, then `handler` with the caller's identity and the call's start,
  // then Record under `rpc`. Returns the first error as the call's status.
  grpc::Status Serve(const char* rpc, grpc::ServerContext* ctx, const Handler& handler);

  // Auth, readiness and drain checks shared by every RPC. Returns the caller's identity: the bearer
  // token's name when tokens are on, else "cn:<common name>" of a verified client certificate,
  // else "" (anonymous).
  absl::StatusOr<std::string> Admit(grpc::ServerContext* ctx) const;
  void Record(const std::string& rpc, const absl::Status& status, Clock::time_point start);

  absl::Status DoCreateSession(const v1::CreateSessionRequest& req, const std::string& identity,
                               v1::CreateSessionResponse* resp);
  absl::Status DoPushFrames(const v1::PushFramesRequest& req, const std::string& session_id,
                            const std::string& identity, v1::PushFramesResponse* resp);
  // Validates and queues one Act. On OK, `done` is called exactly once from a worker thread; on
  // error it is not called.
  absl::Status StartAct(grpc::ServerContext* ctx, const v1::ActRequest& req, const std::string& session_id,
                        const std::string& identity, Clock::time_point start, ActDone done);
  // Answers one StreamSession request on `outbox` (stream_session.cc).
  void HandleStreamRequest(grpc::ServerContext* ctx, const v1::StreamRequest& req, const std::string& identity,
                           StreamOutbox* outbox);
  absl::StatusOr<Instruction> MakeInstruction(const std::string& text);
  uint64_t RandomSeed();
  void UpdateSessionGauge();

  enum class Phase { kStarting, kReady, kDraining };

  const ServiceOptions options_;
  Metrics* const metrics_;
  const TokenAuthenticator* const auth_;
  ServiceBackend backend_;
  std::atomic<Phase> phase_{Phase::kStarting};

  std::mutex seed_mu_;
  std::mt19937_64 seed_rng_;

  std::mutex streams_mu_;
  std::set<StreamOutbox*> streams_;  // Open StreamSession calls, told when the server drains.
};

grpc::Status ToGrpcStatus(const absl::Status& status);

}  // namespace stwam::server
