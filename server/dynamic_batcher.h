// Cross-session dynamic batching: queries from all sessions share model calls. One worker thread per model
// backend (one backend per device) takes, in order of priority: pending history frames (encoded in
// batches, so they never wait behind queries), then a batch of up to max_batch_size queries in
// earliest-deadline-first order once a full batch is waiting or the oldest query has waited
// max_queue_delay. Cancelled and expired queries are dropped before they reach the model.
#pragma once

#include <condition_variable>
#include <deque>
#include <map>
#include <memory>
#include <mutex>
#include <thread>
#include <utility>
#include <vector>

#include "server/batch_policy.h"
#include "server/scheduler.h"

namespace stwam::server {

class DynamicBatcher final : public Scheduler {
 public:
  // `backends` (not owned, must outlive the batcher): one worker thread each. `observer` may be null.
  DynamicBatcher(std::vector<ModelBackend*> backends, BatchingOptions options, SchedulerObserver* observer = nullptr);
  ~DynamicBatcher() override;  // Calls Stop().

  absl::Status Enqueue(std::unique_ptr<QueryRequest> request) override;
  absl::Status EnqueueFrames(std::vector<FrameRequest> frames) override;
  void Stop() override;
  size_t queue_depth() const override;

 private:
  using Key = std::pair<Clock::time_point, uint64_t>;  // (due time, arrival order).

  void WorkerLoop(ModelBackend* backend);
  void RunFrames(ModelBackend* backend, std::vector<FrameRequest> frames);
  void RunQueries(ModelBackend* backend, std::vector<std::unique_ptr<QueryRequest>> batch);
  // Runs `batch` in one model call; returns false (results untouched) if the call failed.
  bool TryRun(ModelBackend* backend, std::vector<std::unique_ptr<QueryRequest>>& batch, absl::Status* error);
  void ReportDepthLocked();

  const BatchPolicy policy_;
  SchedulerObserver* const observer_;
  mutable std::mutex mu_;
  std::condition_variable cv_;
  bool stopping_ = false;
  uint64_t next_seq_ = 0;
  std::map<Key, std::unique_ptr<QueryRequest>> queries_;
  std::deque<FrameRequest> frames_;
  std::vector<std::thread> threads_;
};

}  // namespace stwam::server
