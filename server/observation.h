// Observation messages to validated plain buffers (the composite image and the state).
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "model/config.h"
#include "server/image_decoder.h"
#include "server/model_backend.h"
#include "stwam/v1/policy.pb.h"

namespace stwam::server {

struct DecodedObservation {
  int64_t step = 0;
  std::vector<float> image;  // [3, H, W] composite in [-1, 1].
  std::vector<float> state;  // Empty for history frames that carry none.
  std::optional<uint64_t> noise_seed;
};

// Thread-safe (immutable after construction).
class ObservationDecoder {
 public:
  explicit ObservationDecoder(const ModelConfig& config, ImageLimits limits = {});

  // Validates and decodes `obs`. `require_state`: queries need the state; history frames may omit
  // it (if present it is still checked). INVALID_ARGUMENT messages start with `where` (e.g.
  // "observation" or "frames[3]") and name the field and the limit.
  absl::Status Decode(const v1::Observation& obs, bool require_state, const std::string& where,
                      DecodedObservation* out) const;

  const ImageAssembler& assembler() const { return assembler_; }

 private:
  ImageAssembler assembler_;
  int state_dim_;
};

// Validates an ActRequest's real-time-chunking fields against `config` (0 <= delay <= execution_horizon
// <= action_horizon - delay, delay <= prefix_steps <= action_horizon, prefix_steps x action_dim finite
// values) and copies them to `out`. INVALID_ARGUMENT names the field and the limit.
absl::Status DecodeRtc(const v1::RealTimeChunking& rtc, const ModelConfig& config, RtcInput* out);

}  // namespace stwam::server
