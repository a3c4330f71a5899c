#include "server/observation.h"

#include <cmath>

#include "model/rtc_limits.h"

namespace stwam::server {

ObservationDecoder::ObservationDecoder(const ModelConfig& config, ImageLimits limits)
    : assembler_(config, limits), state_dim_(config.state_dim) {}

absl::Status ObservationDecoder::Decode(const v1::Observation& obs, bool require_state, const std::string& where,
                                        DecodedObservation* out) const {
  auto bad = [&](const std::string& what) { return absl::InvalidArgumentError(where + ": " + what); };
  if (obs.step() < 0) return bad("step " + std::to_string(obs.step()) + " is negative; steps start at 0");
  if (obs.state_size() > 0 || require_state) {
    if (obs.state_size() != state_dim_) {
      return bad("state has " + std::to_string(obs.state_size()) + " values, the model's state_dim is " +
                 std::to_string(state_dim_));
    }
    for (int i = 0; i < obs.state_size(); ++i) {
      const float v = obs.state(i);
      if (!std::isfinite(v)) {
        return bad("state[" + std::to_string(i) + "] is " + (std::isnan(v) ? "NaN" : (v > 0 ? "+inf" : "-inf")) +
                   "; all state values must be finite");
      }
    }
  }
  if (absl::Status st = assembler_.Assemble(obs.images(), &out->image); !st.ok()) {
    return absl::Status(st.code(), where + ": " + std::string(st.message()));
  }
  out->step = obs.step();
  out->state.assign(obs.state().begin(), obs.state().end());
  out->noise_seed = obs.has_noise_seed() ? std::optional<uint64_t>(obs.noise_seed()) : std::nullopt;
  return absl::OkStatus();
}

absl::Status DecodeRtc(const v1::RealTimeChunking& rtc, const ModelConfig& config, RtcInput* out) {
  const std::string error =
      RtcLimitsError(rtc.prefix_steps(), rtc.delay(), rtc.execution_horizon(), config.action_horizon);
  if (!error.empty()) return absl::InvalidArgumentError(error);
  const int64_t expected = static_cast<int64_t>(rtc.prefix_steps()) * config.action_dim;
  if (rtc.prefix_size() != expected) {
    return absl::InvalidArgumentError("rtc.prefix has " + std::to_string(rtc.prefix_size()) +
                                      " values; rtc.prefix_steps x action_dim = " + std::to_string(expected));
  }
  for (int i = 0; i < rtc.prefix_size(); ++i) {
    if (!std::isfinite(rtc.prefix(i))) {
      return absl::InvalidArgumentError("rtc.prefix[" + std::to_string(i) + "] is not finite; all values must be");
    }
  }
  out->prefix.assign(rtc.prefix().begin(), rtc.prefix().end());
  out->prefix_steps = rtc.prefix_steps();
  out->delay = rtc.delay();
  out->execution_horizon = rtc.execution_horizon();
  return absl::OkStatus();
}

}  // namespace stwam::server
