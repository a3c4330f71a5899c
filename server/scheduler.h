// The scheduler interface between the RPC layer and the model backends (Triton style): requests are
// enqueued with a completion callback; the scheduler decides when and with what they run.
#pragma once

#include <chrono>
#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "server/frame_history.h"
#include "server/model_backend.h"

namespace stwam::server {

using Clock = std::chrono::steady_clock;

struct QueryResult {
  std::vector<float> actions;  // [horizon, action_dim].
  StageTimings timings;        // Of the model call this query was part of.
  double queue_ms = 0;         // Enqueue to the start of that model call.
  int batch_size = 0;
  std::vector<int64_t> history_steps;  // Step of the frame read per offset (the query's step = current).
};

struct QueryRequest {
  int64_t step = 0;          // The observation's control step.
  std::vector<float> image;  // [3, H, W] in [-1, 1].
  std::vector<float> state;
  std::vector<std::shared_ptr<FrameSlot>> history;  // One per offset; nullptr = current frame.
  std::shared_ptr<const TextContext> text;
  uint64_t noise_seed = 0;
  std::shared_ptr<FrameSlot> current;         // Receives the current frame's latent (or failure); may be null.
  std::optional<Clock::time_point> deadline;  // The client's deadline, if it set one.
  std::function<bool()> is_cancelled;         // Polled before running; may be empty.
  // Called exactly once with the result or the reason it did not run (CANCELLED, DEADLINE_EXCEEDED,
  // UNAVAILABLE when stopped, or the model's error), from a worker thread.
  std::function<void(absl::StatusOr<QueryResult>)> on_done;
  Clock::time_point enqueue_time{};  // Set by Enqueue.
};

struct FrameRequest {
  std::vector<float> image;         // [3, H, W] in [-1, 1].
  std::shared_ptr<FrameSlot> slot;  // Set ready with the latent, or failed.
};

// Receives scheduler events for metrics. Implementations must be thread-safe and fast.
class SchedulerObserver {
 public:
  virtual ~SchedulerObserver() = default;
  virtual void OnQueueDepth(size_t depth) = 0;
  virtual void OnQueueWait(double seconds) = 0;
  virtual void OnBatch(int size, const StageTimings& timings) = 0;
  virtual void OnFramesEncoded(int count, double seconds) = 0;
};

class Scheduler {
 public:
  virtual ~Scheduler() = default;

  // Queues a query. On OK, on_done will be called exactly once; on error (UNAVAILABLE when stopped,
  // RESOURCE_EXHAUSTED when the queue is full) it is not called. Thread-safe.
  virtual absl::Status Enqueue(std::unique_ptr<QueryRequest> request) = 0;

  // Queues history frames; they are encoded before any query that is enqueued after them. On error
  // the slots are left for the caller to fail. Thread-safe.
  virtual absl::Status EnqueueFrames(std::vector<FrameRequest> frames) = 0;

  // Stops accepting work, runs everything already queued, and joins the workers. Idempotent.
  virtual void Stop() = 0;

  virtual size_t queue_depth() const = 0;
};

}  // namespace stwam::server
