#include "server/stream_session.h"

#include <chrono>
#include <string>
#include <utility>

#include "server/policy_service.h"

namespace stwam::server {

v1::StreamResponse StreamError(uint64_t request_id, const absl::Status& status) {
  v1::StreamResponse r;
  r.set_request_id(request_id);
  r.mutable_error()->set_code(static_cast<int32_t>(status.code()));
  r.mutable_error()->set_message(std::string(status.message()));
  return r;
}

StreamOutbox::StreamOutbox(grpc::ServerContext* ctx, StreamCall* stream, size_t max_backlog, Metrics* metrics)
    : ctx_(ctx), stream_(stream), max_backlog_(max_backlog), metrics_(metrics) {
  writer_ = std::thread([this] { WriterLoop(); });
}

StreamOutbox::~StreamOutbox() { Close(); }

void StreamOutbox::QueueLocked(v1::StreamResponse response) {
  outbox_.push_back(std::move(response));
  if (metrics_) metrics_->AddStreamQueued(1);
}

v1::StreamResponse StreamOutbox::PopLocked() {
  v1::StreamResponse r = std::move(outbox_.front());
  outbox_.pop_front();
  if (metrics_) metrics_->AddStreamQueued(-1);
  return r;
}

// Sends queued responses; ends when reading is over (or the server drains) and every accepted Act
// has been answered. While draining it cancels the call to unblock the reader.
void StreamOutbox::WriterLoop() {
  std::unique_lock<std::mutex> lock(mu_);
  for (;;) {
    cv_.wait(lock, [&] { return !outbox_.empty() || ((reading_done_ || draining_) && outstanding_ == 0); });
    if (!outbox_.empty()) {
      v1::StreamResponse r = PopLocked();
      lock.unlock();
      cv_.notify_all();  // Room for the reader (WaitForRoom).
      stream_->Write(r);
      lock.lock();
      continue;
    }
    if (draining_ && !reading_done_) ctx_->TryCancel();
    return;
  }
}

bool StreamOutbox::WaitForRoom() {
  std::unique_lock<std::mutex> lock(mu_);
  while (outbox_.size() >= max_backlog_) {
    if (ctx_->IsCancelled()) return false;
    cv_.wait_for(lock, std::chrono::milliseconds(50));
  }
  return true;
}

void StreamOutbox::Push(v1::StreamResponse response) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    QueueLocked(std::move(response));
  }
  cv_.notify_all();
}

void StreamOutbox::BeginAct() {
  std::lock_guard<std::mutex> lock(mu_);
  ++outstanding_;
}

void StreamOutbox::EndAct(v1::StreamResponse response) {
  // Notified under the lock: once `outstanding_` reaches 0 the reader may return from Close and
  // destroy the outbox, which it can only do after this unlock.
  std::lock_guard<std::mutex> lock(mu_);
  QueueLocked(std::move(response));
  --outstanding_;
  cv_.notify_all();
}

void StreamOutbox::AbandonAct() {
  std::lock_guard<std::mutex> lock(mu_);
  --outstanding_;
  cv_.notify_all();
}

void StreamOutbox::BeginDrain() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    draining_ = true;
  }
  cv_.notify_all();
}

void StreamOutbox::Close() {
  if (!writer_.joinable()) return;
  {
    std::lock_guard<std::mutex> lock(mu_);
    reading_done_ = true;
  }
  cv_.notify_all();
  writer_.join();
  // An Act accepted just as the drain began may outlive the writer; its EndAct uses the outbox.
  std::unique_lock<std::mutex> lock(mu_);
  cv_.wait(lock, [&] { return outstanding_ == 0; });
  // Answers of such late Acts are never written; they leave the queued-responses gauge here.
  if (metrics_) metrics_->AddStreamQueued(-static_cast<int>(outbox_.size()));
  outbox_.clear();
}

// The StreamSession RPC: reads requests until the client half-closes, the call is cancelled or the
// server drains; each is answered on the outbox, Acts when the batcher has run them.
grpc::Status PolicyServiceImpl::StreamSession(grpc::ServerContext* ctx,
                                              grpc::ServerReaderWriter<v1::StreamResponse, v1::StreamRequest>* stream) {
  return Serve("StreamSession", ctx, [&](const std::string& identity, Clock::time_point) {
    StreamOutbox outbox(ctx, stream, options_.max_stream_backlog, metrics_);
    {
      std::lock_guard<std::mutex> lock(streams_mu_);
      if (phase_.load() == Phase::kDraining) outbox.BeginDrain();
      streams_.insert(&outbox);
    }
    v1::StreamRequest req;
    while (outbox.WaitForRoom() && stream->Read(&req)) HandleStreamRequest(ctx, req, identity, &outbox);
    outbox.Close();
    {
      std::lock_guard<std::mutex> lock(streams_mu_);
      streams_.erase(&outbox);
    }
    return ctx->IsCancelled() ? absl::CancelledError("stream cancelled") : absl::OkStatus();
  });
}

void PolicyServiceImpl::HandleStreamRequest(grpc::ServerContext* ctx, const v1::StreamRequest& req,
                                            const std::string& identity, StreamOutbox* outbox) {
  const auto start = Clock::now();
  const uint64_t id = req.request_id();
  absl::Status st =
      phase_.load() == Phase::kDraining ? absl::UnavailableError("the server is shutting down") : absl::OkStatus();
  if (req.kind_case() == v1::StreamRequest::kFrames) {
    const std::string& sid = req.frames().session_id().empty() ? req.session_id() : req.frames().session_id();
    v1::StreamResponse r;
    r.set_request_id(id);
    if (st.ok()) st = DoPushFrames(req.frames(), sid, identity, r.mutable_frames());
    outbox->Push(st.ok() ? std::move(r) : StreamError(id, st));
    Record("StreamSession/PushFrames", st, start);
  } else if (req.kind_case() == v1::StreamRequest::kAct) {
    const std::string& sid = req.act().session_id().empty() ? req.session_id() : req.act().session_id();
    if (st.ok()) {
      outbox->BeginAct();
      st = StartAct(ctx, req.act(), sid, identity, start,
                    [this, outbox, id, start](absl::StatusOr<v1::ActionChunk> chunk) {
                      Record("StreamSession/Act", chunk.status(), start);
                      if (!chunk.ok()) return outbox->EndAct(StreamError(id, chunk.status()));
                      v1::StreamResponse r;
                      r.set_request_id(id);
                      *r.mutable_chunk() = std::move(*chunk);
                      outbox->EndAct(std::move(r));
                    });
      if (!st.ok()) outbox->AbandonAct();
    }
    if (!st.ok()) {
      outbox->Push(StreamError(id, st));
      Record("StreamSession/Act", st, start);
    }
  } else {
    outbox->Push(StreamError(
        id, absl::InvalidArgumentError("stream request " + std::to_string(id) + " has neither frames nor act")));
  }
}

}  // namespace stwam::server
