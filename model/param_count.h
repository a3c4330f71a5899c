// Parameter counts of a model's components, computed from the config alone (nothing is
// allocated), so the paper-size model can be sized on any machine.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "model/config.h"

namespace stwam {

struct ComponentParameters {
  std::string name;  // "video expert", "semantic expert", "action expert", "CAIR", ...
  int64_t count = 0;
  bool trainable = true;  // false for the frozen encoders.
};

// Every component in a fixed order: the three experts, the proprio encoder, CAIR (when enabled),
// then the frozen DINOv3 and umT5 encoders and (with CAIR) Qwen3-VL. The Wan2.2 VAE encoder is not included.
std::vector<ComponentParameters> CountParameters(const ModelConfig& config);

int64_t ExpertParameterCount(const ExpertConfig& expert, const MoTConfig& mot, bool modulated_head);
int64_t DinoParameterCount(const DinoConfig& dino);
int64_t TextEncoderParameterCount(const TextEncoderConfig& text);

}  // namespace stwam
