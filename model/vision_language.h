// The vision-language model seen from CAIR: [image, prompt] -> final hidden states. ST-WAM uses
// Qwen3-VL-4B-Instruct (a separate implementation); CAIR (model/cair.h) only consumes this output, so
// tests and alternative backends can stand in for the VLM.
#pragma once

#include <torch/torch.h>

#include <string>
#include <vector>

namespace stwam {

struct VisionLanguageOutput {
  // [B, L, hidden_dim()] last-layer hidden states after the language model's final norm, in the
  // encoder's compute dtype and on its device.
  torch::Tensor hidden;
  // [B, L] bool, true = real token. Rows may be padded on either side (consumers must use the mask,
  // never positions); every row has at least one real token. Contents of padded slots are unspecified.
  torch::Tensor mask;
};

// Abstract encoder. Implementations own their weights; the interface holds no state of its own.
// Thread safety is not required: callers serialise Encode calls on one instance.
class VisionLanguageEncoder {
 public:
  virtual ~VisionLanguageEncoder() = default;

  // Encodes one [image, prompt] pair per sample (the image first, then the prompt, in the model's chat
  // template with the generation prompt appended). `images` is [B,3,H,W], floating point in [-1,1],
  // on any device (the implementation moves it); `prompts.size()` must equal B. Throws
  // std::invalid_argument for a malformed input (naming the shape or count at fault) and
  // std::runtime_error when the model itself fails.
  virtual VisionLanguageOutput Encode(const torch::Tensor& images /*[B,3,H,W] in [-1,1]*/,
                                      const std::vector<std::string>& prompts) = 0;

  // Width d of VisionLanguageOutput::hidden (2560 for Qwen3-VL-4B). Never changes for an instance.
  virtual int hidden_dim() const = 0;
};

}  // namespace stwam
