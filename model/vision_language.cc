#include "model/vision_language.h"

#include <stdexcept>

namespace stwam {

VisionLanguageOutput VisionLanguageEncoder::Encode(const torch::Tensor& images,
                                                   const std::vector<std::string>& prompts) {
  if (!images.defined() || images.dim() != 4 || images.size(1) != 3) {
    throw std::invalid_argument("vision-language Encode: images must be [B, 3, H, W]");
  }
  if (static_cast<int64_t>(prompts.size()) != images.size(0)) {
    throw std::invalid_argument("vision-language Encode: " + std::to_string(prompts.size()) + " prompts for " +
                                std::to_string(images.size(0)) + " images");
  }
  std::vector<VisionLanguageTurn> turns;
  for (size_t i = 0; i < prompts.size(); ++i) {
    turns.push_back({{images[static_cast<int64_t>(i)], ""}, {torch::Tensor(), prompts[i]}});
  }
  return EncodeTurns(turns);
}

}  // namespace stwam
