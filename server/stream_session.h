// The sending side of one StreamSession call. The reading handler thread and the batcher's
// completion callbacks queue responses; a writer thread of the outbox's own sends them, so a client
// that reads slowly never blocks the batcher. Torch-free.
#pragma once

#include <grpcpp/grpcpp.h>

#include <condition_variable>
#include <cstddef>
#include <deque>
#include <mutex>
#include <thread>

#include "absl/status/status.h"
#include "server/metrics.h"
#include "stwam/v1/policy.grpc.pb.h"

namespace stwam::server {

using StreamCall = grpc::ServerReaderWriterInterface<v1::StreamResponse, v1::StreamRequest>;

// A response that reports `status` (not OK) for the stream request `request_id`.
v1::StreamResponse StreamError(uint64_t request_id, const absl::Status& status);

class StreamOutbox {
 public:
  // Starts the writer thread. `ctx` and `stream` are not owned and must outlive the outbox; at most
  // `max_backlog` (>= 1) responses wait unread before WaitForRoom blocks. `metrics` may be null.
  StreamOutbox(grpc::ServerContext* ctx, StreamCall* stream, size_t max_backlog, Metrics* metrics);
  // Calls Close().
  ~StreamOutbox();

  StreamOutbox(const StreamOutbox&) = delete;
  StreamOutbox& operator=(const StreamOutbox&) = delete;

  // Blocks the reader while the backlog is full, so HTTP/2 flow control stops the client's sends.
  // False once the call is cancelled. Called from the reading thread.
  bool WaitForRoom();

  // Queues an answer. Thread-safe.
  void Push(v1::StreamResponse response);

  // An Act of this stream was handed to the batcher: Close waits for its EndAct. Thread-safe.
  void BeginAct();
  // Queues the answer of an Act begun with BeginAct. Thread-safe; the outbox may be destroyed as soon
  // as the last EndAct returns.
  void EndAct(v1::StreamResponse response);
  // An Act begun with BeginAct that the batcher refused (it will get no EndAct). Thread-safe.
  void AbandonAct();

  // The server drains: once the Acts in flight are answered, the writer stops and cancels the call,
  // which ends the reader's blocked Read. Thread-safe; idempotent.
  void BeginDrain();

  // Reading is over: waits until every Act is answered and every answer written (during a drain,
  // answers that arrive after the writer stopped are dropped), then joins the writer. Idempotent;
  // called from the reading thread.
  void Close();

 private:
  void WriterLoop();
  // The outbox changes only through these, so the queued-responses gauge always matches it; `mu_`
  // is held.
  void QueueLocked(v1::StreamResponse response);
  v1::StreamResponse PopLocked();

  grpc::ServerContext* const ctx_;
  StreamCall* const stream_;
  const size_t max_backlog_;
  Metrics* const metrics_;

  std::mutex mu_;
  std::condition_variable cv_;
  std::deque<v1::StreamResponse> outbox_;
  int outstanding_ = 0;  // Acts begun and not yet ended or abandoned.
  bool reading_done_ = false;
  bool draining_ = false;
  std::thread writer_;
};

}  // namespace stwam::server
