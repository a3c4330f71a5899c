// The real-time-chunking request limits without LibTorch, shared by the policy and the server's
// request validation (see model/rtc.h for the sampler side).
#pragma once

#include <cstdint>
#include <string>

namespace stwam {

// Empty when a request with `prefix_steps` prefix rows, delay d and execution horizon s is valid for
// chunks of `horizon` steps (0 <= d <= s <= horizon - d, d <= prefix_steps <= horizon); else what is
// wrong, naming the field and the limit, e.g. "rtc.delay 9 must be <= rtc.execution_horizon 8".
std::string RtcLimitsError(int64_t prefix_steps, int64_t delay, int64_t execution_horizon, int64_t horizon);

}  // namespace stwam
