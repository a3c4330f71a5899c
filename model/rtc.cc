#include "model/rtc.h"

#include <algorithm>
#include <cmath>
#include <limits>

namespace stwam {

torch::Tensor RtcPrefixWeights(int64_t horizon, int64_t delay, int64_t execution_horizon, int64_t prefix_length) {
  auto w = torch::zeros({horizon}, torch::kFloat32);
  auto a = w.accessor<float, 1>();
  const int64_t end = horizon - execution_horizon;  // First step with weight 0.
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
  if (!r.prefix.defined() || r.prefix.dim() != 2 || r.prefix.size(1) != action_dim) {
    return "rtc.prefix must be [prefix_steps, " + std::to_string(action_dim) + "]";
  }
  std::string error = RtcLimitsError(r.prefix.size(0), r.delay, r.execution_horizon, horizon);
  if (error.empty() && !torch::isfinite(r.prefix).all().item<bool>()) error = "rtc.prefix has NaN or infinite values";
  return error;
}

}  // namespace stwam
