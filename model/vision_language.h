// The vision-language model seen from CAIR: user turns of images and text -> last hidden states. ST-WAM
// uses Qwen3-VL-4B-Instruct (a separate implementation); CAIR (model/cair.h) only consumes this output,
// so tests and alternative backends can stand in for the VLM.
#pragma once

#include <torch/torch.h>

#include <string>
#include <vector>

namespace stwam {

struct VisionLanguageOutput {
  // [B, L, hidden_dim()] last hidden states (which one, before or after the language model's final
  // norm, is the implementation's documented choice), in the encoder's compute dtype and on its device.
  torch::Tensor hidden;
  // [B, L] bool, true = real token. Rows may be padded on either side (consumers must use the mask,
  // never positions); every row has at least one real token. Contents of padded slots are unspecified.
  torch::Tensor mask;
};

// One piece of a user turn: an image when `image` is defined ([3, H, W], floating point in [-1, 1], on
// any device), otherwise the text.
struct VisionLanguagePart {
  torch::Tensor image;
  std::string text;
};
using VisionLanguageTurn = std::vector<VisionLanguagePart>;

// Abstract encoder. Implementations own their weights; the interface holds no state of its own.
// Thread safety is not required: callers serialise Encode calls on one instance.
class VisionLanguageEncoder {
 public:
  virtual ~VisionLanguageEncoder() = default;

  // Encodes one user turn per sample, its parts in order (images of any size, several per turn), in
  // the model's chat template with the generation prompt appended. Throws std::invalid_argument for a
  // malformed input (naming the part at fault) and std::runtime_error when the model itself fails.
  virtual VisionLanguageOutput EncodeTurns(const std::vector<VisionLanguageTurn>& turns) = 0;

  // The ST-WAM case: one [image, prompt] turn per sample. `images` is [B,3,H,W], floating point in
  // [-1,1], on any device; `prompts.size()` must equal B (else std::invalid_argument).
  VisionLanguageOutput Encode(const torch::Tensor& images, const std::vector<std::string>& prompts);

  // Width d of VisionLanguageOutput::hidden (2560 for Qwen3-VL-4B). Never changes for an instance.
  virtual int hidden_dim() const = 0;
};

}  // namespace stwam
