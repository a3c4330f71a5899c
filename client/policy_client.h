// stwam_client: a thin client of the stwam.v1 PolicyService (gRPC). Torch-free by design: it runs
// on a robot's small computer.
//
//   auto client = stwam::client::PolicyClient::Connect(options);   // channel + GetPolicyInfo
//   auto session = (*client)->CreateSession("open the drawer");    // one episode
//   (*session)->PushFrames({obs_1, obs_2});                        // history between queries
//   auto chunk = (*session)->Act(obs_3);                           // [horizon, action_dim]
//   (*session)->Reset("push the puck");                            // next episode
//   // ~Session closes it on the server.
//
// Every call carries a deadline (ClientOptions), the bearer token when one is set and the session's
// affinity key (below), and is retried with exponential backoff while the server answers UNAVAILABLE
// (connection lost, model still loading, draining) or CANCELLED (this library never cancels its own
// calls, so that comes from a server shutting down under the call). Retrying is safe for every RPC of
// this API: frames and queries at a step the session already holds replace it. A session the server
// no longer knows (NOT_FOUND: evicted after its idle timeout, or the server restarted) is re-created
// with the same instruction when `reopen_lost_sessions` is set; its history then starts afresh.
//
// Session affinity: behind a proxy that spreads calls over several replicas, every call of a session
// must reach the replica that holds it. Each Session draws a random routing key before its
// CreateSession and sends it as `ClientOptions::affinity_header` on every call of the session
// (streams included), so a proxy that hashes on that header (deploy/nginx) keeps the session on one
// replica; a re-created session draws a new key, as it may land elsewhere. The key is not the session
// id: that is a secret and exists only after CreateSession returns.
#pragma once

#include <grpcpp/grpcpp.h>

#include <atomic>
#include <chrono>
#include <cstdint>
#include <functional>
#include <future>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <utility>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "stwam/v1/policy.grpc.pb.h"

namespace stwam::client {

namespace v1 = ::stwam::v1;

struct ClientOptions {
  std::string target = "127.0.0.1:50051";  // host:port (any gRPC target URI).

  // TLS (off unless use_tls). PEM file paths; an empty root file means the system roots. A client
  // certificate and key enable mutual TLS. tls_server_name overrides the name checked against the
  // server's certificate (e.g. when connecting by IP).
  bool use_tls = false;
  std::string tls_root_certs_file;
  std::string tls_client_cert_file;
  std::string tls_client_key_file;
  std::string tls_server_name;

  // Sent as `authorization: Bearer <token>` on every call when non-empty.
  std::string auth_token;

  // Metadata key of the session-affinity routing key (lowercase, a legal gRPC header name); empty
  // sends none. proto/stwam/v1/policy.proto names the default.
  std::string affinity_header = "x-stwam-session";

  // Per-call deadlines.
  std::chrono::milliseconds info_timeout{5000};
  std::chrono::milliseconds session_timeout{10000};  // Create/Reset/Close.
  std::chrono::milliseconds push_timeout{5000};
  std::chrono::milliseconds act_timeout{60000};
  std::chrono::milliseconds stream_timeout{std::chrono::hours(24)};  // Whole StreamSession call.
  // Connect keeps retrying GetPolicyInfo (server starting, model loading) for this long.
  std::chrono::milliseconds connect_timeout{60000};

  // Retries on UNAVAILABLE / CANCELLED: at most max_attempts tries per call, sleeping initial_backoff,
  // multiplied by backoff_multiplier up to max_backoff, with +-20% jitter.
  int max_attempts = 5;
  std::chrono::milliseconds initial_backoff{100};
  std::chrono::milliseconds max_backoff{5000};
  double backoff_multiplier = 2.0;

  bool reopen_lost_sessions = true;
  std::string client_name = "stwam_client";
  int max_message_bytes = 64 << 20;
};

// Reads a bearer token from a file (surrounding whitespace stripped). NOT_FOUND / INVALID_ARGUMENT
// (empty) on failure.
absl::StatusOr<std::string> ReadTokenFile(const std::string& path);

// grpc::Status -> absl::Status (same codes), the message prefixed with `what`.
absl::Status FromGrpc(const grpc::Status& status, const std::string& what);

// The backoff before retry `attempt` (1-based) without jitter; exposed for tests.
std::chrono::milliseconds BackoffDelay(const ClientOptions& options, int attempt);

// A fresh session-affinity key: 128 random bits as 32 lowercase hex characters.
std::string NewAffinityKey();

// OK when `header` may carry the affinity key: empty, or a lowercase gRPC header name that is not
// reserved (no leading ':' or "grpc-", no "-bin" suffix, not `authorization`). INVALID_ARGUMENT otherwise.
absl::Status ValidateAffinityHeader(const std::string& header);

class Session;
class SessionStream;

// Thread-safe; owns the channel. Sessions and streams it creates must not outlive it.
class PolicyClient {
 public:
  // Builds the channel from `options` and fetches PolicyInfo, retrying UNAVAILABLE / DEADLINE_EXCEEDED
  // until options.connect_timeout. Errors: the last RPC status, or INVALID_ARGUMENT for unreadable
  // TLS files or a bad affinity_header.
  static absl::StatusOr<std::unique_ptr<PolicyClient>> Connect(const ClientOptions& options);
  // Same over an existing channel (in-process servers, tests).
  static absl::StatusOr<std::unique_ptr<PolicyClient>> ConnectChannel(std::shared_ptr<grpc::Channel> channel,
                                                                      const ClientOptions& options);
  ~PolicyClient();

  // The PolicyInfo fetched by Connect.
  const v1::PolicyInfo& info() const { return info_; }
  const ClientOptions& options() const { return options_; }
  // A fresh GetPolicyInfo call.
  absl::StatusOr<v1::PolicyInfo> FetchPolicyInfo();

  // Opens a session (episode 0) for `instruction`.
  absl::StatusOr<std::unique_ptr<Session>> CreateSession(const std::string& instruction);

  // Calls retried after UNAVAILABLE or CANCELLED so far (all sessions).
  int64_t retries() const { return retries_.load(); }

 private:
  friend class Session;
  friend class SessionStream;
  PolicyClient(std::shared_ptr<grpc::Channel> channel, const ClientOptions& options);
  // Deadline, token and, when `affinity_key` is not empty, the affinity header.
  void Prepare(grpc::ClientContext* ctx, std::chrono::milliseconds timeout, const std::string& affinity_key) const;
  // Runs `call` in a fresh context per attempt (prepared as above) with the retry policy.
  grpc::Status WithRetry(const std::function<grpc::Status(grpc::ClientContext*)>& call,
                         std::chrono::milliseconds timeout, const std::string& affinity_key);
  // A key for a new session: empty when no affinity header is configured.
  std::string DrawAffinityKey() const;

  ClientOptions options_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::PolicyService::Stub> stub_;
  v1::PolicyInfo info_;
  std::atomic<int64_t> retries_{0};
};

// One server session. PushFrames and Act may be called concurrently from two threads (at most one
// Act in flight: the server rejects a second with FAILED_PRECONDITION); Reset/Close must not race
// with them.
class Session {
 public:
  ~Session();  // Closes the session on the server (best effort) unless Close() was called.
  Session(const Session&) = delete;
  Session& operator=(const Session&) = delete;

  std::string id() const;
  // The affinity key sent with this session's calls (empty when ClientOptions names no header).
  std::string affinity_key() const;
  uint64_t episode() const { return episode_.load(); }
  const std::string& instruction() const { return instruction_; }
  // Times the session was re-created after NOT_FOUND.
  int reopened() const { return reopened_.load(); }

  // Starts a new episode (clears the server-side history); optionally a new instruction.
  absl::Status Reset(const std::optional<std::string>& instruction = std::nullopt);
  // History frames (strictly increasing steps, all accepted or none).
  absl::StatusOr<v1::PushFramesResponse> PushFrames(const std::vector<v1::Observation>& frames);
  // One observation in, one chunk out; `rtc` (may be null) asks for real-time chunking (see
  // v1::RealTimeChunking).
  absl::StatusOr<v1::ActionChunk> Act(const v1::Observation& observation, const v1::RealTimeChunking* rtc = nullptr);
  absl::Status Close();

  // Opens a StreamSession call bound to this session.
  absl::StatusOr<std::unique_ptr<SessionStream>> OpenStream();

 private:
  friend class PolicyClient;
  Session(PolicyClient* client, std::string id, std::string affinity_key, std::string instruction);
  // Re-creates the session after NOT_FOUND (when allowed), under a new affinity key. True when a new
  // id is in place.
  bool Reopen(const std::string& lost_id);
  // The id and the affinity key, read together.
  std::pair<std::string, std::string> Route() const;

  PolicyClient* client_;
  mutable std::mutex mu_;
  std::string id_;
  std::string affinity_key_;
  std::string instruction_;
  std::atomic<uint64_t> episode_{0};
  std::atomic<int> reopened_{0};
  bool closed_ = false;
};

// The bidirectional StreamSession RPC with a reader thread that completes futures by request id.
// Send* may be called from any thread (writes are serialised). A failure of the whole stream
// completes every pending future with the stream's final status; per-message errors complete only
// their own future.
class SessionStream {
 public:
  ~SessionStream();  // Half-closes, waits for pending responses, joins the reader.

  std::future<absl::StatusOr<v1::PushFramesResponse>> SendFrames(const std::vector<v1::Observation>& frames);
  std::future<absl::StatusOr<v1::ActionChunk>> SendAct(const v1::Observation& observation,
                                                       const v1::RealTimeChunking* rtc = nullptr);
  // Half-closes and returns the call's final status (idempotent).
  absl::Status Finish();

 private:
  friend class Session;
  SessionStream(PolicyClient* client, std::string session_id, const std::string& affinity_key);
  void ReaderLoop();
  void FailAll(const absl::Status& status);

  PolicyClient* client_;
  std::string session_id_;
  grpc::ClientContext ctx_;
  std::unique_ptr<grpc::ClientReaderWriter<v1::StreamRequest, v1::StreamResponse>> stream_;
  std::mutex write_mu_;
  std::mutex mu_;
  uint64_t next_id_ = 1;
  std::map<uint64_t, std::promise<absl::StatusOr<v1::PushFramesResponse>>> frame_waiters_;
  std::map<uint64_t, std::promise<absl::StatusOr<v1::ActionChunk>>> act_waiters_;
  bool writes_done_ = false;
  bool broken_ = false;
  absl::Status final_status_;
  std::thread reader_;
};

}  // namespace stwam::client
