// Qwen3-VL as ST-WAM's vision-language encoder: [image, prompt] in the chat template with the
// generation prompt -> final-norm hidden states and their padding mask (model/vision_language.h).
#pragma once

#include <torch/torch.h>

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "model/config.h"
#include "model/encoders/bpe_tokenizer.h"
#include "model/encoders/qwen3_vl/text_decoder.h"
#include "model/encoders/qwen3_vl/vision_tower.h"
#include "model/io/tensor_map.h"
#include "model/vision_language.h"

namespace stwam {

// The weights: `visual` (vision tower) and `language_model` (text decoder), i.e. the Hugging Face
// checkpoint's keys without their leading "model." (lm_head is not needed for hidden states).
class Qwen3VlModelImpl : public torch::nn::Module {
 public:
  explicit Qwen3VlModelImpl(const VlmConfig& config);
  const VlmConfig& config() const { return config_; }

  Qwen3VlVisionTower visual{nullptr};
  Qwen3VlTextDecoder language_model{nullptr};

 private:
  VlmConfig config_;
};
TORCH_MODULE(Qwen3VlModel);

// Number of parameters of Qwen3VlModelImpl(config), computed arithmetically (nothing allocated).
// Qwen3-VL-4B (tied embeddings, so lm_head adds nothing): about 4.44B.
int64_t Qwen3VlParameterCount(const VlmConfig& config);

// Reads Qwen3-VL weights from `path`: a .safetensors file or a Hugging Face shard index
// (model.safetensors.index.json, shards resolved next to it), keys `model.visual.*` and
// `model.language_model.*` (`lm_head.*` ignored). Loads strictly: throws WeightError naming every
// missing, unexpected or mis-shaped key, or an unreadable file.
void LoadQwen3VlWeights(Qwen3VlModelImpl& model, const std::string& path);
// Writes the weights with Hugging Face key names, float32 on the CPU: one .safetensors file, or for a
// path ending in .index.json one shard "model-00001-of-00001.safetensors" beside the index.
// Throws std::runtime_error on I/O errors.
void SaveQwen3VlWeights(const Qwen3VlModelImpl& model, const std::string& path);

// Token ids, masks and M-RoPE positions of a batch of [image, prompt] chat prompts.
struct Qwen3VlInputs {
  torch::Tensor input_ids;     // [B, L] int64, right-padded with the pad token.
  torch::Tensor mask;          // [B, L] bool, true = real token.
  torch::Tensor position_ids;  // [3, B, L] int64 (t, h, w); 1 at padded slots, as the reference.
  torch::Tensor attention;     // [B, 1, L, L] bool: causal over real keys (a padded query also sees itself).
  int64_t image_offset = 0;    // First image-pad position (the same in every row).
  int64_t image_tokens = 0;    // Merged image tokens per sample.
};

class Qwen3VlEncoder final : public VisionLanguageEncoder {
 public:
  // Shares `model` (its device/dtype are used). Throws std::invalid_argument if the tokenizer lacks a
  // chat/vision special token or has ids beyond config.vocab_size.
  Qwen3VlEncoder(Qwen3VlModel model, BpeTokenizer tokenizer);

  VisionLanguageOutput Encode(const torch::Tensor& images, const std::vector<std::string>& prompts) override;
  int hidden_dim() const override { return model_->config().hidden_dim; }

  // The CPU-side inputs for prompts whose image has grid_h x grid_w patches (t = 1). Thread-safe.
  Qwen3VlInputs BuildInputs(const std::vector<std::string>& prompts, int64_t grid_h, int64_t grid_w) const;

 private:
  Qwen3VlModel model_;
  BpeTokenizer tokenizer_;
  std::vector<int64_t> prefix_;  // "<|im_start|>user\n<|vision_start|>"
  int64_t image_pad_ = 0, pad_ = 0;
};

}  // namespace stwam
