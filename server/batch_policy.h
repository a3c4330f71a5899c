// When the dynamic batcher dispatches and in which order: a pure policy object, separate from the
// queue mechanics so it can be tested and swapped.
#pragma once

#include <chrono>
#include <cstddef>

#include "server/scheduler.h"

namespace stwam::server {

struct BatchingOptions {
  int max_batch_size = 8;
  std::chrono::microseconds max_queue_delay{std::chrono::milliseconds(5)};
  // Requests without a client deadline are ordered as if due this long after they arrived, so
  // deadline-carrying requests go first but cannot starve the others forever.
  std::chrono::milliseconds default_deadline{std::chrono::seconds(30)};
  size_t max_queue_size = 4096;
};

class BatchPolicy {
 public:
  explicit BatchPolicy(BatchingOptions options);

  const BatchingOptions& options() const { return options_; }

  // Earliest deadline first: the time by which `request` is due.
  Clock::time_point DueTime(const QueryRequest& request) const;

  // When a queue of `depth` queries, the oldest enqueued at `oldest`, should be dispatched: at once
  // when a full batch is waiting, else when the oldest has waited max_queue_delay.
  Clock::time_point DispatchTime(size_t depth, Clock::time_point oldest) const;

  // True when `request` must be dropped instead of run: cancelled, or its deadline passed.
  static bool ShouldDrop(const QueryRequest& request, Clock::time_point now, absl::Status* why);

 private:
  BatchingOptions options_;
};

}  // namespace stwam::server
