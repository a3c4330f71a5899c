// Fuzzes the request validation of the whole PolicyServiceImpl (server/policy_service.h) with the
// FakeBackend model (tests/server/fake_backend.h) behind a real DynamicBatcher and SessionStore. Each
// input (format and camera layouts: observation_config.h) opens a session, pushes every frame but
// the last as history (PushFrames), sends the last as the query (Act), and closes the session. An
// empty session_id in the request means "the session just created"; any other id is used as given.
// Selector bit 1 resets the session (ResetSession with a new instruction) before the Act. Every RPC
// must return OK or one of the documented client-error codes, never INTERNAL/UNKNOWN; an OK Act must
// carry a well-formed chunk.
#include <grpcpp/grpcpp.h>
#include <spdlog/spdlog.h>

#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <memory>
#include <string>

#include "fuzz/fuzz_util.h"
#include "fuzz/observation_config.h"
#include "server/dynamic_batcher.h"
#include "server/fake_backend.h"
#include "server/policy_service.h"

namespace stwam::fuzz {
namespace {

using server::PolicyServiceImpl;

// One service per camera layout; the FakeBackend does not care about image sizes.
struct Stack {
  server::testing::FakeBackend backend;
  const ModelConfig config;
  server::SessionStore sessions{MakeStoreOptions(config)};
  server::TextCache texts{4, [this](const std::string& text) { return backend.EncodeInstruction(text); }};
  server::ObservationDecoder decoder{config};
  server::DynamicBatcher batcher{{&backend}, MakeBatchingOptions()};
  PolicyServiceImpl service{server::ServiceOptions{}, nullptr, nullptr};

  explicit Stack(int layout) : config(ObservationLayout(layout)) {
    service.Activate(server::ServiceBackend{&config, &sessions, &texts, &batcher, &decoder});
  }

  static server::SessionStoreOptions MakeStoreOptions(const ModelConfig& config) {
    server::SessionStoreOptions o;
    o.max_sessions = 4;
    o.history_offsets = config.history_offsets;
    return o;
  }
  static server::BatchingOptions MakeBatchingOptions() {
    server::BatchingOptions o;
    o.max_batch_size = 1;  // A lone query runs at once.
    return o;
  }
};

// The FakeBackend logs every call it sees, so the stacks are rebuilt now and then to keep a long run's
// memory flat.
Stack& GetStack(int layout) {
  static std::unique_ptr<Stack> stacks[2];
  static uint64_t calls = 0;
  if (calls++ % 100000 == 0) {
    spdlog::set_level(spdlog::level::off);  // Every rejected request is logged at info.
    for (int i = 0; i < 2; ++i) {
      stacks[i].reset();
      stacks[i] = std::make_unique<Stack>(i);
    }
  }
  return *stacks[layout];
}

void CheckClientError(const grpc::Status& st, const char* rpc) {
  const auto code = st.error_code();
  if (Verbose()) std::fprintf(stderr, "%s: %d %s\n", rpc, static_cast<int>(code), st.error_message().c_str());
  FUZZ_CHECK(code == grpc::StatusCode::OK || code == grpc::StatusCode::INVALID_ARGUMENT ||
                 code == grpc::StatusCode::NOT_FOUND || code == grpc::StatusCode::FAILED_PRECONDITION,
             "%s returned code %d: %s", rpc, static_cast<int>(code), st.error_message().c_str());
}

}  // namespace
}  // namespace stwam::fuzz

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace stwam;
  if (size < 1) return 0;
  v1::PushFramesRequest req;
  if (!req.ParseFromArray(data + 1, static_cast<int>(size - 1))) return 0;
  fuzz::Stack& s = fuzz::GetStack(fuzz::LayoutOf(data, size));

  std::string id;
  {
    grpc::ServerContext ctx;
    v1::CreateSessionRequest create;
    create.set_instruction("pick up the fuzz");
    v1::CreateSessionResponse created;
    const grpc::Status st = s.service.CreateSession(&ctx, &create, &created);
    FUZZ_CHECK(st.ok(), "CreateSession: %s", st.error_message().c_str());
    id = created.session_id();
  }
  const std::string sid = req.session_id().empty() ? id : req.session_id();

  if (req.frames_size() > 1) {
    v1::PushFramesRequest push = req;
    push.set_session_id(sid);
    push.mutable_frames()->RemoveLast();
    grpc::ServerContext ctx;
    v1::PushFramesResponse resp;
    const grpc::Status st = s.service.PushFrames(&ctx, &push, &resp);
    fuzz::CheckClientError(st, "PushFrames");
    if (st.ok()) FUZZ_CHECK(resp.accepted() == push.frames_size(), "accepted %d", resp.accepted());
  }
  if (data[0] & 2) {
    grpc::ServerContext ctx;
    v1::ResetSessionRequest reset;
    reset.set_session_id(sid);
    reset.set_instruction("put down the fuzz");
    v1::ResetSessionResponse resp;
    fuzz::CheckClientError(s.service.ResetSession(&ctx, &reset, &resp), "ResetSession");
  }
  {
    grpc::ServerContext ctx;
    v1::ActRequest act;
    act.set_session_id(sid);
    if (req.frames_size() > 0) *act.mutable_observation() = req.frames(req.frames_size() - 1);
    v1::ActionChunk chunk;
    const grpc::Status st = s.service.Act(&ctx, &act, &chunk);
    // The FakeBackend fails a whole model call for the poison state 666 (INVALID_ARGUMENT too).
    fuzz::CheckClientError(st, "Act");
    if (st.ok()) {
      const ModelConfig& c = s.config;
      FUZZ_CHECK(chunk.horizon() == c.action_horizon && chunk.action_dim() == c.action_dim &&
                     chunk.actions_size() == c.action_horizon * c.action_dim,
                 "chunk %dx%d with %d actions", chunk.horizon(), chunk.action_dim(), chunk.actions_size());
      FUZZ_CHECK(chunk.step() == act.observation().step(), "chunk step %lld", static_cast<long long>(chunk.step()));
      FUZZ_CHECK(chunk.history_steps_size() == static_cast<int>(c.history_offsets.size()), "%d history steps",
                 chunk.history_steps_size());
      for (int64_t h : chunk.history_steps())
        FUZZ_CHECK(h >= 0 && h <= chunk.step(), "history step %lld", static_cast<long long>(h));
    }
  }
  {
    grpc::ServerContext ctx;
    v1::CloseSessionRequest close;
    close.set_session_id(id);
    v1::CloseSessionResponse resp;
    const grpc::Status st = s.service.CloseSession(&ctx, &close, &resp);
    FUZZ_CHECK(st.ok(), "CloseSession: %s", st.error_message().c_str());
  }
  return 0;
}
