#include "model/rtc_limits.h"

namespace stwam {

std::string RtcLimitsError(int64_t prefix_steps, int64_t delay, int64_t execution_horizon, int64_t horizon) {
  const auto n = [](int64_t v) { return std::to_string(v); };
  if (delay < 0) return "rtc.delay " + n(delay) + " must be >= 0";
  if (execution_horizon < delay) {
    return "rtc.delay " + n(delay) + " must be <= rtc.execution_horizon " + n(execution_horizon);
  }
  if (execution_horizon > horizon - delay) {
    return "rtc.execution_horizon " + n(execution_horizon) +
           " must be <= action_horizon - rtc.delay = " + n(horizon - delay);
  }
  if (prefix_steps < delay || prefix_steps > horizon) {
    return "rtc.prefix_steps " + n(prefix_steps) + " must be between rtc.delay = " + n(delay) +
           " and action_horizon = " + n(horizon);
  }
  return "";
}

}  // namespace stwam
