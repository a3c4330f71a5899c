#include "server/batch_policy.h"

#include <algorithm>

namespace stwam::server {

BatchPolicy::BatchPolicy(BatchingOptions options) : options_(options) {
  options_.max_batch_size = std::max(1, options_.max_batch_size);
  if (options_.max_queue_delay.count() < 0) options_.max_queue_delay = std::chrono::microseconds(0);
}

Clock::time_point BatchPolicy::DueTime(const QueryRequest& request) const {
  if (request.deadline) return *request.deadline;
  return request.enqueue_time + options_.default_deadline;
}

Clock::time_point BatchPolicy::DispatchTime(size_t depth, Clock::time_point oldest) const {
  if (depth >= static_cast<size_t>(options_.max_batch_size)) return Clock::time_point::min();
  return oldest + options_.max_queue_delay;
}

bool BatchPolicy::ShouldDrop(const QueryRequest& request, Clock::time_point now, absl::Status* why) {
  if (request.is_cancelled && request.is_cancelled()) {
    *why = absl::CancelledError("the request was cancelled before it reached the model");
    return true;
  }
  if (request.deadline && *request.deadline <= now) {
    *why = absl::DeadlineExceededError("the deadline passed while the request was queued");
    return true;
  }
  return false;
}

}  // namespace stwam::server
