#include "server/policy_service.h"

#include <spdlog/spdlog.h>

#include <future>
#include <utility>

#include "server/stream_session.h"

namespace stwam::server {

namespace {

double MsSince(Clock::time_point t) { return std::chrono::duration<double, std::milli>(Clock::now() - t).count(); }

// Session ids are bearer secrets: logs show a prefix only.
std::string ShortId(const std::string& id) { return id.substr(0, 8); }

std::optional<Clock::time_point> SteadyDeadline(const grpc::ServerContext* ctx) {
  const auto d = ctx->deadline();
  if (d == std::chrono::system_clock::time_point::max()) return std::nullopt;
  const auto left = d - std::chrono::system_clock::now();
  return Clock::now() + std::chrono::duration_cast<Clock::duration>(left);
}

void FillTimings(const QueryResult& r, double decode_ms, double server_ms, v1::Timings* t) {
  t->set_queue_ms(r.queue_ms);
  t->set_server_ms(server_ms);
  t->set_decode_ms(decode_ms);
  t->set_inference_ms(r.timings.total);
  t->set_vae_ms(r.timings.vae);
  t->set_dino_ms(r.timings.dino);
  t->set_vlm_ms(r.timings.vlm);
  t->set_cair_ms(r.timings.cair);
  t->set_prefill_ms(r.timings.prefill);
  t->set_denoise_ms(r.timings.denoise);
  t->set_batch_size(r.batch_size);
}

// The PolicyInfo fields that come from the model config.
void FillPolicyInfo(const ModelConfig& c, v1::PolicyInfo* resp) {
  resp->set_api_version("stwam.v1");
  resp->set_model_name(c.name);
  resp->set_model_version(c.version);
  resp->set_action_dim(c.action_dim);
  resp->set_state_dim(c.state_dim);
  resp->set_action_horizon(c.action_horizon);
  for (const auto& cam : c.cameras) {
    auto* ci = resp->add_cameras();
    ci->set_name(cam.name);
    ci->set_width(cam.width);
    ci->set_height(cam.height);
    ci->set_x(cam.x);
    ci->set_y(cam.y);
    ci->set_rotate_180(cam.rotate_180);
  }
  resp->set_control_hz(c.control_hz);
  resp->set_replan_steps(c.replan_steps);
  resp->set_rtc_beta(c.rtc.beta);
  resp->set_rtc_training_max_delay(c.rtc.training_max_delay);
  for (int o : c.history_offsets) resp->add_history_offsets(o);
  for (auto e : {v1::RAW_RGB8, v1::JPEG, v1::PNG}) resp->add_encodings(e);
  resp->set_composite_width(c.image_width);
  resp->set_composite_height(c.image_height);
}

}  // namespace

grpc::Status ToGrpcStatus(const absl::Status& status) {
  if (status.ok()) return grpc::Status::OK;
  return grpc::Status(static_cast<grpc::StatusCode>(status.code()), std::string(status.message()));
}

PolicyServiceImpl::PolicyServiceImpl(ServiceOptions options, Metrics* metrics, const TokenAuthenticator* auth)
    : options_(std::move(options)), metrics_(metrics), auth_(auth), seed_rng_(std::random_device{}()) {}

PolicyServiceImpl::~PolicyServiceImpl() = default;

void PolicyServiceImpl::Activate(ServiceBackend backend) {
  backend_ = backend;
  phase_.store(Phase::kReady, std::memory_order_release);
}

void PolicyServiceImpl::BeginDrain() {
  phase_.store(Phase::kDraining, std::memory_order_release);
  std::lock_guard<std::mutex> lock(streams_mu_);
  for (StreamOutbox* s : streams_) s->BeginDrain();
}

absl::StatusOr<std::string> PolicyServiceImpl::Admit(grpc::ServerContext* ctx) const {
  std::string identity;
  if (auth_ && auth_->enabled()) {
    std::optional<std::string_view> header;
    const auto& md = ctx->client_metadata();
    if (auto it = md.find("authorization"); it != md.end())
      header = std::string_view(it->second.data(), it->second.size());
    auto who = auth_->Authenticate(header);
    if (!who.ok()) return who.status();
    identity = std::move(*who);
  } else if (auto auth_ctx = ctx->auth_context(); auth_ctx && auth_ctx->IsPeerAuthenticated()) {
    // Mutual TLS without tokens: the verified client certificate names the caller.
    const auto cn = auth_ctx->FindPropertyValues("x509_common_name");
    if (!cn.empty()) identity = "cn:" + std::string(cn.front().data(), cn.front().size());
  }
  switch (phase_.load(std::memory_order_acquire)) {
    case Phase::kStarting:
      return absl::UnavailableError("the model is still loading; retry when health is SERVING");
    case Phase::kDraining:
      return absl::UnavailableError("the server is shutting down");
    case Phase::kReady:
      break;
  }
  return identity;
}

void PolicyServiceImpl::Record(const std::string& rpc, const absl::Status& status, Clock::time_point start) {
  const double seconds = std::chrono::duration<double>(Clock::now() - start).count();
  if (metrics_) metrics_->ObserveRequest(rpc, status.code(), seconds);
  if (status.ok()) {
    SPDLOG_DEBUG("{} OK in {:.2f} ms", rpc, seconds * 1e3);
  } else if (status.code() == absl::StatusCode::kInternal || status.code() == absl::StatusCode::kUnknown) {
    spdlog::error("{} failed: {}", rpc, status.ToString());
  } else {
    spdlog::info("{} -> {}: {}", rpc, StatusCodeName(status.code()), std::string(status.message()));
  }
}

void PolicyServiceImpl::UpdateSessionGauge() {
  if (metrics_ && backend_.sessions) metrics_->SetSessionsActive(backend_.sessions->size());
}

uint64_t PolicyServiceImpl::RandomSeed() {
  std::lock_guard<std::mutex> lock(seed_mu_);
  return seed_rng_();
}

absl::StatusOr<Instruction> PolicyServiceImpl::MakeInstruction(const std::string& text) {
  if (text.empty()) return absl::InvalidArgumentError("instruction is empty");
  if (text.size() > options_.max_instruction_bytes) {
    return absl::InvalidArgumentError("instruction has " + std::to_string(text.size()) + " bytes, the limit is " +
                                      std::to_string(options_.max_instruction_bytes));
  }
  auto ctx = backend_.texts->Get(text);
  if (!ctx.ok()) return ctx.status();
  return Instruction{text, *ctx};
}

grpc::Status PolicyServiceImpl::Serve(const char* rpc, grpc::ServerContext* ctx, const Handler& handler) {
  const auto start = Clock::now();
  absl::StatusOr<std::string> identity = Admit(ctx);
  const absl::Status st = identity.ok() ? handler(*identity, start) : identity.status();
  Record(rpc, st, start);
  return ToGrpcStatus(st);
}

grpc::Status PolicyServiceImpl::GetPolicyInfo(grpc::ServerContext* ctx, const v1::GetPolicyInfoRequest*,
                                              v1::PolicyInfo* resp) {
  return Serve("GetPolicyInfo", ctx, [&](const std::string&, Clock::time_point) {
    FillPolicyInfo(*backend_.config, resp);
    resp->set_max_batch_size(options_.max_batch_size);
    resp->set_max_message_bytes(options_.max_message_bytes);
    resp->set_device(options_.device);
    resp->set_dtype(options_.dtype);
    resp->set_max_sessions(static_cast<int32_t>(backend_.sessions->options().max_sessions));
    resp->set_session_idle_timeout_s(std::chrono::duration<double>(backend_.sessions->options().idle_timeout).count());
    return absl::OkStatus();
  });
}

grpc::Status PolicyServiceImpl::CreateSession(grpc::ServerContext* ctx, const v1::CreateSessionRequest* req,
                                              v1::CreateSessionResponse* resp) {
  return Serve("CreateSession", ctx, [&](const std::string& identity, Clock::time_point) {
    absl::Status st = DoCreateSession(*req, identity, resp);
    UpdateSessionGauge();
    return st;
  });
}

absl::Status PolicyServiceImpl::DoCreateSession(const v1::CreateSessionRequest& req, const std::string& identity,
                                                v1::CreateSessionResponse* resp) {
  if (req.client_name().size() > options_.max_client_name_bytes) {
    return absl::InvalidArgumentError("client_name has " + std::to_string(req.client_name().size()) +
                                      " bytes, the limit is " + std::to_string(options_.max_client_name_bytes));
  }
  // Refuse at the limit before paying for the text encoder; Create checks again atomically.
  const SessionStoreOptions& limits = backend_.sessions->options();
  if (backend_.sessions->size() >= limits.max_sessions) {
    return absl::ResourceExhaustedError("session limit of " + std::to_string(limits.max_sessions) +
                                        " reached (--max_sessions); close idle sessions first");
  }
  auto instruction = MakeInstruction(req.instruction());
  if (!instruction.ok()) return instruction.status();
  auto session = backend_.sessions->Create(std::move(*instruction), req.client_name(), identity);
  if (!session.ok()) return session.status();
  resp->set_session_id((*session)->id());
  resp->set_idle_timeout_s(std::chrono::duration<double>(limits.idle_timeout).count());
  spdlog::info("session {} created for client '{}'{} ({} open)", ShortId((*session)->id()), req.client_name(),
               identity.empty() ? "" : " of identity '" + identity + "'", backend_.sessions->size());
  return absl::OkStatus();
}

grpc::Status PolicyServiceImpl::ResetSession(grpc::ServerContext* ctx, const v1::ResetSessionRequest* req,
                                             v1::ResetSessionResponse* resp) {
  return Serve("ResetSession", ctx, [&](const std::string& identity, Clock::time_point) -> absl::Status {
    auto session = backend_.sessions->Get(req->session_id(), identity);
    if (!session.ok()) return session.status();
    std::optional<Instruction> instruction;
    if (req->has_instruction()) {
      auto made = MakeInstruction(req->instruction());
      if (!made.ok()) return made.status();
      instruction = std::move(*made);
    }
    resp->set_episode((*session)->Reset(std::move(instruction)));
    return absl::OkStatus();
  });
}

grpc::Status PolicyServiceImpl::CloseSession(grpc::ServerContext* ctx, const v1::CloseSessionRequest* req,
                                             v1::CloseSessionResponse*) {
  return Serve("CloseSession", ctx, [&](const std::string& identity, Clock::time_point) {
    absl::Status st = backend_.sessions->Close(req->session_id(), identity);
    if (st.ok()) spdlog::info("session {} closed ({} open)", ShortId(req->session_id()), backend_.sessions->size());
    UpdateSessionGauge();
    return st;
  });
}

absl::Status PolicyServiceImpl::DoPushFrames(const v1::PushFramesRequest& req, const std::string& session_id,
                                             const std::string& identity, v1::PushFramesResponse* resp) {
  auto session = backend_.sessions->Get(session_id, identity);
  if (!session.ok()) return session.status();
  if (req.frames_size() > options_.max_frames_per_push) {
    return absl::InvalidArgumentError("frames has " + std::to_string(req.frames_size()) + " entries, the limit is " +
                                      std::to_string(options_.max_frames_per_push) +
                                      " per request (--max_frames_per_push)");
  }
  std::vector<DecodedObservation> frames(static_cast<size_t>(req.frames_size()));
  std::vector<int64_t> steps(frames.size());
  for (int i = 0; i < req.frames_size(); ++i) {
    absl::Status st = backend_.decoder->Decode(req.frames(i), /*require_state=*/false,
                                               "frames[" + std::to_string(i) + "]", &frames[static_cast<size_t>(i)]);
    if (!st.ok()) return st;
    steps[static_cast<size_t>(i)] = frames[static_cast<size_t>(i)].step;
  }
  auto latest = (*session)->AddFrames(steps, [&](std::vector<std::shared_ptr<FrameSlot>> slots) {
    std::vector<FrameRequest> work(slots.size());
    for (size_t i = 0; i < slots.size(); ++i) {
      work[i].image = std::move(frames[i].image);
      work[i].slot = std::move(slots[i]);
    }
    return backend_.scheduler->EnqueueFrames(std::move(work));
  });
  if (!latest.ok()) return latest.status();
  if (metrics_) metrics_->AddFrames(req.frames_size());
  resp->set_accepted(req.frames_size());
  resp->set_latest_step(*latest);
  return absl::OkStatus();
}

grpc::Status PolicyServiceImpl::PushFrames(grpc::ServerContext* ctx, const v1::PushFramesRequest* req,
                                           v1::PushFramesResponse* resp) {
  return Serve("PushFrames", ctx, [&](const std::string& identity, Clock::time_point) {
    return DoPushFrames(*req, req->session_id(), identity, resp);
  });
}

absl::Status PolicyServiceImpl::StartAct(grpc::ServerContext* ctx, const v1::ActRequest& req,
                                         const std::string& session_id, const std::string& identity,
                                         Clock::time_point start, ActDone done) {
  auto session_or = backend_.sessions->Get(session_id, identity);
  if (!session_or.ok()) return session_or.status();
  std::shared_ptr<Session> session = *session_or;
  if (!req.has_observation()) return absl::InvalidArgumentError("observation is missing");
  DecodedObservation obs;
  if (absl::Status st = backend_.decoder->Decode(req.observation(), /*require_state=*/true, "observation", &obs);
      !st.ok()) {
    return st;
  }
  std::optional<RtcInput> rtc;
  if (req.has_rtc()) {
    if (absl::Status st = DecodeRtc(req.rtc(), *backend_.config, &rtc.emplace()); !st.ok()) return st;
  }
  const double decode_ms = MsSince(start);
  auto ticket = session->BeginAct(obs.step);
  if (!ticket.ok()) return ticket.status();

  auto q = std::make_unique<QueryRequest>();
  q->step = obs.step;
  q->image = std::move(obs.image);
  q->state = std::move(obs.state);
  q->history = ticket->history;
  q->text = ticket->text;
  q->noise_seed = obs.noise_seed ? *obs.noise_seed : RandomSeed();
  q->rtc = std::move(rtc);
  q->current = ticket->current;
  q->deadline = SteadyDeadline(ctx);
  q->is_cancelled = [ctx] { return ctx->IsCancelled(); };
  const uint64_t seed = q->noise_seed;
  const int64_t step = ticket->step;
  const uint64_t episode = ticket->episode;
  const int horizon = backend_.config->action_horizon, action_dim = backend_.config->action_dim;
  q->on_done = [session, seed, step, episode, horizon, action_dim, decode_ms, start,
                done = std::move(done)](absl::StatusOr<QueryResult> result) {
    session->EndAct();
    if (!result.ok()) {
      done(result.status());
      return;
    }
    v1::ActionChunk chunk;
    chunk.set_session_id(session->id());
    chunk.set_step(step);
    chunk.set_horizon(horizon);
    chunk.set_action_dim(action_dim);
    chunk.mutable_actions()->Add(result->actions.begin(), result->actions.end());
    chunk.set_noise_seed(seed);
    chunk.set_episode(episode);
    chunk.mutable_history_steps()->Add(result->history_steps.begin(), result->history_steps.end());
    FillTimings(*result, decode_ms, MsSince(start), chunk.mutable_timings());
    done(std::move(chunk));
  };
  std::shared_ptr<FrameSlot> current = ticket->current;
  if (absl::Status st = backend_.scheduler->Enqueue(std::move(q)); !st.ok()) {
    current->SetFailed();
    session->EndAct();
    return st;
  }
  if (metrics_) metrics_->AddFrames(1);
  return absl::OkStatus();
}

grpc::Status PolicyServiceImpl::Act(grpc::ServerContext* ctx, const v1::ActRequest* req, v1::ActionChunk* resp) {
  return Serve("Act", ctx, [&](const std::string& identity, Clock::time_point start) {
    // Owned by the callback so the batcher's thread never touches a dead promise.
    auto promise = std::make_shared<std::promise<absl::StatusOr<v1::ActionChunk>>>();
    auto future = promise->get_future();
    absl::Status st = StartAct(ctx, *req, req->session_id(), identity, start,
                               [promise](absl::StatusOr<v1::ActionChunk> r) { promise->set_value(std::move(r)); });
    if (!st.ok()) return st;
    absl::StatusOr<v1::ActionChunk> chunk = future.get();
    if (!chunk.ok()) return chunk.status();
    chunk->mutable_timings()->set_server_ms(MsSince(start));
    *resp = std::move(*chunk);
    return absl::OkStatus();
  });
}

}  // namespace stwam::server
