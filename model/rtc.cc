#include "model/rtc.h"

#include <algorithm>
#include <cmath>
#include <limits>

namespace stwam {

torch::Tensor RtcPrefixWeights(int64_t horizon, int64_t delay, int64_t exec_horizon, int64_t prefix_length) {
  auto w = torch::zeros({horizon}, torch::kFloat32);
  auto a = w.accessor<float, 1>();
  const int64_t end = horizon - exec_horizon;  // First step with weight 0.
  const double span = static_cast<double>(end - delay + 1);
  for (int64_t i = 0; i < std::min(horizon, prefix_length); ++i) {
    if (i < delay) {
      a[i] = 1.0f;
    } else if (i < end) {
      const double c = static_cast<double>(end - i) / span;
      a[i] = static_cast<float>(c * std::expm1(c) / std::expm1(1.0));
    }
  }
  return w;
}

double RtcGuidanceWeight(double sigma, double beta) {
  if (sigma >= 1.0 || sigma <= 0.0) return beta;  // The unclipped weight is infinite at both ends.
  const double tau = 1.0 - sigma;
  return std::min(beta, (tau * tau + sigma * sigma) / (tau * sigma));
}

std::string RtcRequestError(const RtcRequest& r, int64_t horizon, int64_t action_dim) {
  const auto n = [](int64_t v) { return std::to_string(v); };
  if (r.delay < 0) return "rtc.delay " + n(r.delay) + " must be >= 0";
  if (r.exec_horizon < r.delay) {
    return "rtc.delay " + n(r.delay) + " must be <= rtc.exec_horizon " + n(r.exec_horizon);
  }
  if (r.exec_horizon > horizon - r.delay) {
    return "rtc.exec_horizon " + n(r.exec_horizon) + " must be <= action_horizon - rtc.delay = " +
           n(horizon - r.delay);
  }
  if (!r.prefix.defined() || r.prefix.dim() != 2 || r.prefix.size(1) != action_dim) {
    return "rtc.prefix must be [n, " + n(action_dim) + "]";
  }
  const int64_t len = r.prefix.size(0);
  if (len < r.delay || len > horizon) {
    return "rtc.prefix has " + n(len) + " steps; it needs between rtc.delay = " + n(r.delay) +
           " and action_horizon = " + n(horizon);
  }
  if (!torch::isfinite(r.prefix).all().item<bool>()) return "rtc.prefix has NaN or infinite values";
  return "";
}

}  // namespace stwam
