#include "client/policy_client.h"

#include <algorithm>
#include <cstdio>
#include <random>

#include "common/file_util.h"

namespace stwam::client {

namespace {

// The bytes of `path`; INVALID_ARGUMENT "<what>: cannot read '<path>'" when it cannot be read.
absl::StatusOr<std::string> ReadNamedFile(const std::string& path, const std::string& what) {
  std::string bytes;
  if (!stwam::ReadFile(path, &bytes)) return absl::InvalidArgumentError(what + ": cannot read '" + path + "'");
  return bytes;
}

// CANCELLED too: the library never cancels its own unary calls, so a CANCELLED one was cut off by a
// server shutting down (gRPC cancels calls still pending at the end of its drain).
bool Retryable(const grpc::Status& st) {
  return st.error_code() == grpc::StatusCode::UNAVAILABLE || st.error_code() == grpc::StatusCode::CANCELLED;
}

void SleepWithJitter(std::chrono::milliseconds base) {
  thread_local std::mt19937 rng(std::random_device{}());
  std::uniform_real_distribution<double> jitter(0.8, 1.2);
  std::this_thread::sleep_for(std::chrono::duration<double, std::milli>(base.count() * jitter(rng)));
}

}  // namespace

absl::StatusOr<std::string> ReadTokenFile(const std::string& path) {
  auto text = ReadNamedFile(path, "auth token file");
  if (!text.ok()) return absl::NotFoundError(text.status().message());
  std::string t = *text;
  const auto b = t.find_first_not_of(" \t\r\n");
  const auto e = t.find_last_not_of(" \t\r\n");
  if (b == std::string::npos) return absl::InvalidArgumentError("auth token file '" + path + "' is empty");
  return t.substr(b, e - b + 1);
}

absl::Status FromGrpc(const grpc::Status& status, const std::string& what) {
  if (status.ok()) return absl::OkStatus();
  return absl::Status(static_cast<absl::StatusCode>(status.error_code()), what + ": " + status.error_message());
}

std::string NewAffinityKey() {
  // std::random_device reads the kernel's generator on Linux; one draw per session is cheap.
  std::random_device rd;
  std::uniform_int_distribution<uint32_t> word;
  char buf[33];
  std::snprintf(buf, sizeof(buf), "%08x%08x%08x%08x", word(rd), word(rd), word(rd), word(rd));
  return std::string(buf, 32);
}

absl::Status ValidateAffinityHeader(const std::string& header) {
  if (header.empty()) return absl::OkStatus();
  auto bad = [&](const std::string& why) {
    return absl::InvalidArgumentError("affinity_header '" + header + "': " + why);
  };
  for (char c : header) {
    const bool ok = (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9') || c == '-' || c == '_' || c == '.';
    if (!ok) return bad("only lowercase letters, digits, '-', '_' and '.' are allowed");
  }
  if (header.rfind("grpc-", 0) == 0) return bad("the grpc- prefix is reserved");
  if (header.size() >= 4 && header.compare(header.size() - 4, 4, "-bin") == 0) return bad("-bin marks binary values");
  if (header == "authorization") return bad("carries the bearer token");
  return absl::OkStatus();
}

std::chrono::milliseconds BackoffDelay(const ClientOptions& o, int attempt) {
  double ms = static_cast<double>(o.initial_backoff.count());
  for (int i = 1; i < attempt; ++i) ms *= o.backoff_multiplier;
  return std::chrono::milliseconds(static_cast<int64_t>(std::min(ms, static_cast<double>(o.max_backoff.count()))));
}

// ---------------------------------------------------------------------------------------------
// PolicyClient

PolicyClient::PolicyClient(std::shared_ptr<grpc::Channel> channel, const ClientOptions& options)
    : options_(options), channel_(std::move(channel)), stub_(v1::PolicyService::NewStub(channel_)) {}

PolicyClient::~PolicyClient() = default;

absl::StatusOr<std::unique_ptr<PolicyClient>> PolicyClient::Connect(const ClientOptions& options) {
  if (absl::Status st = ValidateAffinityHeader(options.affinity_header); !st.ok()) return st;
  std::shared_ptr<grpc::ChannelCredentials> creds;
  grpc::ChannelArguments args;
  args.SetMaxSendMessageSize(options.max_message_bytes);
  args.SetMaxReceiveMessageSize(options.max_message_bytes);
  // gRPC re-dials a lost connection by itself; bound its backoff like ours.
  args.SetInt(GRPC_ARG_INITIAL_RECONNECT_BACKOFF_MS, static_cast<int>(options.initial_backoff.count()));
  args.SetInt(GRPC_ARG_MIN_RECONNECT_BACKOFF_MS, static_cast<int>(options.initial_backoff.count()));
  args.SetInt(GRPC_ARG_MAX_RECONNECT_BACKOFF_MS, static_cast<int>(options.max_backoff.count()));
  if (options.use_tls) {
    grpc::SslCredentialsOptions ssl;
    if (!options.tls_root_certs_file.empty()) {
      auto pem = ReadNamedFile(options.tls_root_certs_file, "tls_root_certs_file");
      if (!pem.ok()) return pem.status();
      ssl.pem_root_certs = *pem;
    }
    if (options.tls_client_cert_file.empty() != options.tls_client_key_file.empty()) {
      return absl::InvalidArgumentError("mutual TLS needs both tls_client_cert_file and tls_client_key_file");
    }
    if (!options.tls_client_cert_file.empty()) {
      auto cert = ReadNamedFile(options.tls_client_cert_file, "tls_client_cert_file");
      if (!cert.ok()) return cert.status();
      auto key = ReadNamedFile(options.tls_client_key_file, "tls_client_key_file");
      if (!key.ok()) return key.status();
      ssl.pem_cert_chain = *cert;
      ssl.pem_private_key = *key;
    }
    if (!options.tls_server_name.empty()) args.SetSslTargetNameOverride(options.tls_server_name);
    creds = grpc::SslCredentials(ssl);
  } else {
    creds = grpc::InsecureChannelCredentials();
  }
  return ConnectChannel(grpc::CreateCustomChannel(options.target, creds, args), options);
}

absl::StatusOr<std::unique_ptr<PolicyClient>> PolicyClient::ConnectChannel(std::shared_ptr<grpc::Channel> channel,
                                                                           const ClientOptions& options) {
  if (absl::Status st = ValidateAffinityHeader(options.affinity_header); !st.ok()) return st;
  std::unique_ptr<PolicyClient> client(new PolicyClient(std::move(channel), options));
  const auto deadline = std::chrono::steady_clock::now() + options.connect_timeout;
  for (int attempt = 1;; ++attempt) {
    grpc::ClientContext ctx;
    client->Prepare(&ctx, options.info_timeout, /*affinity_key=*/"");
    ctx.set_wait_for_ready(true);  // Wait for the connection instead of failing fast.
    v1::GetPolicyInfoRequest req;
    grpc::Status st = client->stub_->GetPolicyInfo(&ctx, req, &client->info_);
    if (st.ok()) return client;
    const bool again =
        st.error_code() == grpc::StatusCode::UNAVAILABLE || st.error_code() == grpc::StatusCode::DEADLINE_EXCEEDED;
    if (!again || std::chrono::steady_clock::now() + BackoffDelay(options, attempt) >= deadline) {
      return FromGrpc(st, "GetPolicyInfo from " + options.target);
    }
    client->retries_++;
    SleepWithJitter(BackoffDelay(options, attempt));
  }
}

void PolicyClient::Prepare(grpc::ClientContext* ctx, std::chrono::milliseconds timeout,
                           const std::string& affinity_key) const {
  ctx->set_deadline(std::chrono::system_clock::now() + timeout);
  if (!options_.auth_token.empty()) ctx->AddMetadata("authorization", "Bearer " + options_.auth_token);
  if (!affinity_key.empty()) ctx->AddMetadata(options_.affinity_header, affinity_key);
}

std::string PolicyClient::DrawAffinityKey() const {
  return options_.affinity_header.empty() ? std::string() : NewAffinityKey();
}

grpc::Status PolicyClient::WithRetry(const std::function<grpc::Status(grpc::ClientContext*)>& call,
                                     std::chrono::milliseconds timeout, const std::string& affinity_key) {
  for (int attempt = 1;; ++attempt) {
    grpc::ClientContext ctx;
    Prepare(&ctx, timeout, affinity_key);
    grpc::Status st = call(&ctx);
    if (!Retryable(st) || attempt >= options_.max_attempts) return st;
    retries_++;
    SleepWithJitter(BackoffDelay(options_, attempt));
  }
}

absl::StatusOr<v1::PolicyInfo> PolicyClient::FetchPolicyInfo() {
  v1::PolicyInfo info;
  grpc::Status st =
      WithRetry([&](grpc::ClientContext* ctx) { return stub_->GetPolicyInfo(ctx, v1::GetPolicyInfoRequest(), &info); },
                options_.info_timeout, /*affinity_key=*/"");
  if (!st.ok()) return FromGrpc(st, "GetPolicyInfo");
  return info;
}

absl::StatusOr<std::unique_ptr<Session>> PolicyClient::CreateSession(const std::string& instruction) {
  v1::CreateSessionRequest req;
  req.set_instruction(instruction);
  req.set_client_name(options_.client_name);
  v1::CreateSessionResponse resp;
  // Drawn before the call: the proxy must route CreateSession itself to the replica that will hold it.
  std::string key = DrawAffinityKey();
  grpc::Status st = WithRetry([&](grpc::ClientContext* ctx) { return stub_->CreateSession(ctx, req, &resp); },
                              options_.session_timeout, key);
  if (!st.ok()) return FromGrpc(st, "CreateSession");
  return std::unique_ptr<Session>(new Session(this, resp.session_id(), std::move(key), instruction));
}

// ---------------------------------------------------------------------------------------------
// Session

Session::Session(PolicyClient* client, std::string id, std::string affinity_key, std::string instruction)
    : client_(client),
      id_(std::move(id)),
      affinity_key_(std::move(affinity_key)),
      instruction_(std::move(instruction)) {}

Session::~Session() {
  std::string id, key;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (closed_) return;
    closed_ = true;
    id = id_;
    key = affinity_key_;
  }
  // One short attempt: the server evicts idle sessions anyway.
  grpc::ClientContext ctx;
  client_->Prepare(
      &ctx, std::min<std::chrono::milliseconds>(client_->options_.session_timeout, std::chrono::milliseconds(2000)),
      key);
  v1::CloseSessionRequest req;
  req.set_session_id(id);
  v1::CloseSessionResponse resp;
  (void)client_->stub_->CloseSession(&ctx, req, &resp);
}

std::string Session::id() const {
  std::lock_guard<std::mutex> lock(mu_);
  return id_;
}

std::string Session::affinity_key() const {
  std::lock_guard<std::mutex> lock(mu_);
  return affinity_key_;
}

std::pair<std::string, std::string> Session::Route() const {
  std::lock_guard<std::mutex> lock(mu_);
  return {id_, affinity_key_};
}

bool Session::Reopen(const std::string& lost_id) {
  if (!client_->options_.reopen_lost_sessions) return false;
  std::lock_guard<std::mutex> lock(mu_);
  if (closed_) return false;
  if (id_ != lost_id) return true;  // Another thread already re-created it.
  v1::CreateSessionRequest req;
  req.set_instruction(instruction_);
  req.set_client_name(client_->options_.client_name);
  v1::CreateSessionResponse resp;
  // The new session may be placed on another replica: it gets a key of its own.
  std::string key = client_->DrawAffinityKey();
  grpc::Status st =
      client_->WithRetry([&](grpc::ClientContext* ctx) { return client_->stub_->CreateSession(ctx, req, &resp); },
                         client_->options_.session_timeout, key);
  if (!st.ok()) return false;
  id_ = resp.session_id();
  affinity_key_ = std::move(key);
  episode_ = 0;
  reopened_++;
  return true;
}

absl::Status Session::Reset(const std::optional<std::string>& instruction) {
  for (int pass = 0;; ++pass) {
    const auto [sid, key] = Route();
    v1::ResetSessionRequest req;
    req.set_session_id(sid);
    if (instruction) req.set_instruction(*instruction);
    v1::ResetSessionResponse resp;
    grpc::Status st =
        client_->WithRetry([&](grpc::ClientContext* ctx) { return client_->stub_->ResetSession(ctx, req, &resp); },
                           client_->options_.session_timeout, key);
    if (st.ok()) {
      if (instruction) {
        std::lock_guard<std::mutex> lock(mu_);
        instruction_ = *instruction;
      }
      episode_ = resp.episode();
      return absl::OkStatus();
    }
    if (st.error_code() == grpc::StatusCode::NOT_FOUND && pass == 0) {
      if (instruction) {
        std::lock_guard<std::mutex> lock(mu_);
        instruction_ = *instruction;
      }
      // A fresh session is a fresh episode: nothing left to reset.
      if (Reopen(sid)) return absl::OkStatus();
    }
    return FromGrpc(st, "ResetSession");
  }
}

absl::StatusOr<v1::PushFramesResponse> Session::PushFrames(const std::vector<v1::Observation>& frames) {
  for (int pass = 0;; ++pass) {
    const auto [sid, key] = Route();
    v1::PushFramesRequest req;
    req.set_session_id(sid);
    for (const auto& f : frames) *req.add_frames() = f;
    v1::PushFramesResponse resp;
    grpc::Status st =
        client_->WithRetry([&](grpc::ClientContext* ctx) { return client_->stub_->PushFrames(ctx, req, &resp); },
                           client_->options_.push_timeout, key);
    if (st.ok()) return resp;
    if (st.error_code() == grpc::StatusCode::NOT_FOUND && pass == 0 && Reopen(sid)) continue;
    return FromGrpc(st, "PushFrames");
  }
}

absl::StatusOr<v1::ActionChunk> Session::Act(const v1::Observation& observation, const v1::RealTimeChunking* rtc) {
  for (int pass = 0;; ++pass) {
    const auto [sid, key] = Route();
    v1::ActRequest req;
    req.set_session_id(sid);
    *req.mutable_observation() = observation;
    if (rtc) *req.mutable_rtc() = *rtc;
    v1::ActionChunk chunk;
    grpc::Status st =
        client_->WithRetry([&](grpc::ClientContext* ctx) { return client_->stub_->Act(ctx, req, &chunk); },
                           client_->options_.act_timeout, key);
    if (st.ok()) return chunk;
    if (st.error_code() == grpc::StatusCode::NOT_FOUND && pass == 0 && Reopen(sid)) continue;
    return FromGrpc(st, "Act");
  }
}

absl::Status Session::Close() {
  std::string sid, key;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (closed_) return absl::FailedPreconditionError("session already closed");
    closed_ = true;
    sid = id_;
    key = affinity_key_;
  }
  v1::CloseSessionRequest req;
  req.set_session_id(sid);
  v1::CloseSessionResponse resp;
  grpc::Status st =
      client_->WithRetry([&](grpc::ClientContext* ctx) { return client_->stub_->CloseSession(ctx, req, &resp); },
                         client_->options_.session_timeout, key);
  return FromGrpc(st, "CloseSession");
}

absl::StatusOr<std::unique_ptr<SessionStream>> Session::OpenStream() {
  const auto [sid, key] = Route();
  std::unique_ptr<SessionStream> s(new SessionStream(client_, sid, key));
  if (!s->stream_) return absl::UnavailableError("StreamSession: could not start the call");
  return s;
}

// ---------------------------------------------------------------------------------------------
// SessionStream

SessionStream::SessionStream(PolicyClient* client, std::string session_id, const std::string& affinity_key)
    : client_(client), session_id_(std::move(session_id)) {
  client_->Prepare(&ctx_, client_->options_.stream_timeout, affinity_key);
  stream_ = client_->stub_->StreamSession(&ctx_);
  if (stream_) reader_ = std::thread([this] { ReaderLoop(); });
}

SessionStream::~SessionStream() { (void)Finish(); }

void SessionStream::FailAll(const absl::Status& status) {
  std::lock_guard<std::mutex> lock(mu_);
  broken_ = true;
  final_status_ = status;
  const absl::Status err = status.ok() ? absl::CancelledError("StreamSession ended before answering") : status;
  for (auto& [id, p] : frame_waiters_) p.set_value(err);
  for (auto& [id, p] : act_waiters_) p.set_value(err);
  frame_waiters_.clear();
  act_waiters_.clear();
}

void SessionStream::ReaderLoop() {
  v1::StreamResponse resp;
  while (stream_->Read(&resp)) {
    std::lock_guard<std::mutex> lock(mu_);
    const uint64_t id = resp.request_id();
    absl::Status err = resp.has_error()
                           ? absl::Status(static_cast<absl::StatusCode>(resp.error().code()), resp.error().message())
                           : absl::OkStatus();
    if (auto it = act_waiters_.find(id); it != act_waiters_.end()) {
      if (resp.has_chunk()) {
        it->second.set_value(std::move(*resp.mutable_chunk()));
      } else {
        it->second.set_value(err.ok() ? absl::InternalError("StreamSession: act answered without a chunk") : err);
      }
      act_waiters_.erase(it);
    } else if (auto fit = frame_waiters_.find(id); fit != frame_waiters_.end()) {
      if (resp.has_frames()) {
        fit->second.set_value(std::move(*resp.mutable_frames()));
      } else {
        fit->second.set_value(err.ok() ? absl::InternalError("StreamSession: frames answered without an ack") : err);
      }
      frame_waiters_.erase(fit);
    }
  }
  {
    // No write may run concurrently with Finish().
    std::lock_guard<std::mutex> lock(write_mu_);
    writes_done_ = true;
  }
  grpc::Status st = stream_->Finish();
  FailAll(FromGrpc(st, "StreamSession"));
}

std::future<absl::StatusOr<v1::PushFramesResponse>> SessionStream::SendFrames(
    const std::vector<v1::Observation>& frames) {
  std::promise<absl::StatusOr<v1::PushFramesResponse>> p;
  auto f = p.get_future();
  v1::StreamRequest req;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (broken_ || !stream_) {
      p.set_value(final_status_.ok() ? absl::FailedPreconditionError("StreamSession is closed") : final_status_);
      return f;
    }
    req.set_request_id(next_id_++);
    frame_waiters_.emplace(req.request_id(), std::move(p));
  }
  req.set_session_id(session_id_);
  for (const auto& o : frames) *req.mutable_frames()->add_frames() = o;
  std::lock_guard<std::mutex> lock(write_mu_);
  // A failed write ends the call; the reader then completes the waiter with the final status.
  if (!writes_done_) stream_->Write(req);
  return f;
}

std::future<absl::StatusOr<v1::ActionChunk>> SessionStream::SendAct(const v1::Observation& observation,
                                                                    const v1::RealTimeChunking* rtc) {
  std::promise<absl::StatusOr<v1::ActionChunk>> p;
  auto f = p.get_future();
  v1::StreamRequest req;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (broken_ || !stream_) {
      p.set_value(final_status_.ok() ? absl::FailedPreconditionError("StreamSession is closed") : final_status_);
      return f;
    }
    req.set_request_id(next_id_++);
    act_waiters_.emplace(req.request_id(), std::move(p));
  }
  req.set_session_id(session_id_);
  *req.mutable_act()->mutable_observation() = observation;
  if (rtc) *req.mutable_act()->mutable_rtc() = *rtc;
  std::lock_guard<std::mutex> lock(write_mu_);
  if (!writes_done_) stream_->Write(req);
  return f;
}

absl::Status SessionStream::Finish() {
  if (!stream_) return absl::UnavailableError("StreamSession: no call");
  {
    std::lock_guard<std::mutex> lock(write_mu_);
    if (!writes_done_) {
      writes_done_ = true;
      stream_->WritesDone();
    }
  }
  if (reader_.joinable()) reader_.join();
  std::lock_guard<std::mutex> lock(mu_);
  return final_status_;
}

}  // namespace stwam::client
