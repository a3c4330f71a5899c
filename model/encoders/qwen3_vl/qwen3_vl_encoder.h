// Qwen3-VL as ST-WAM's vision-language encoder: user turns of images and text in the chat template with
// the generation prompt -> the last hidden states CAIR reads and their padding mask
// (model/vision_language.h).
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

// One piece of a tokenised user turn: the text, or (grid.h > 0) an image of that patch grid.
struct Qwen3VlSegment {
  std::string text;
  Qwen3VlGrid grid{1, 0, 0};
};

// Token ids, masks and M-RoPE positions of a batch of user turns.
struct Qwen3VlInputs {
  torch::Tensor input_ids;         // [B, L] int64, right-padded with the pad token.
  torch::Tensor mask;              // [B, L] bool, true = real token.
  torch::Tensor position_ids;      // [3, B, L] int64 (t, h, w) as get_rope_index; 1 at padded slots.
  torch::Tensor attention;         // [B, 1, L, L] bool: causal over real keys; a padded query sees none.
  torch::Tensor image_mask;        // [B, L] bool, true at <|image_pad|> tokens.
  std::vector<Qwen3VlGrid> grids;  // The images in the order their tokens appear (batch, then position).
};

// Everything one forward pass computed, for parity checks and debugging.
struct Qwen3VlTrace {
  Qwen3VlVisionOutput vision;
  torch::Tensor inputs_embeds;  // [B, L, hidden]: token embeddings, image rows replaced by image embeds.
  Qwen3VlTextOutput text;
};

// Encodes user turns as Qwen3VLForConditionalGeneration does (chat template with the generation prompt,
// no system turn) and returns the hidden state that config().hidden_state names.
class Qwen3VlEncoder final : public VisionLanguageEncoder {
 public:
  // Shares `model` (its device/dtype are used). Throws std::invalid_argument if the tokenizer lacks a
  // chat/vision special token or has ids beyond config.vocab_size.
  Qwen3VlEncoder(Qwen3VlModel model, BpeTokenizer tokenizer);

  VisionLanguageOutput EncodeTurns(const std::vector<VisionLanguageTurn>& turns) override;
  int hidden_dim() const override { return model_->config().hidden_dim; }

  // The CPU-side inputs of user turns whose images have the given grids (t must be 1). Thread-safe.
  // Throws std::invalid_argument for an empty batch or a grid not divisible by the merge size.
  Qwen3VlInputs BuildInputs(const std::vector<std::vector<Qwen3VlSegment>>& turns) const;
  // One [image, prompt] turn per prompt, every image grid_h x grid_w patches.
  Qwen3VlInputs BuildInputs(const std::vector<std::string>& prompts, int64_t grid_h, int64_t grid_w) const;

  // Runs the model on built inputs and preprocessed pixels ([patches, 3 * temporal * patch^2], the
  // images' rows concatenated in inputs.grids order). `trace` keeps every intermediate.
  Qwen3VlTrace Forward(const Qwen3VlInputs& inputs, const torch::Tensor& pixel_values, bool trace = false);

 private:
  Qwen3VlModel model_;
  BpeTokenizer tokenizer_;
  int64_t image_pad_ = 0, pad_ = 0;
};

}  // namespace stwam
