// The Qwen3 text decoder of Qwen3-VL (Hugging Face `model.language_model.*` names): GQA attention with
// per-head q/k RMSNorm and interleaved multimodal RoPE, SwiGLU MLP, final RMSNorm. One forward pass
// over whole sequences (no KV cache); DeepStack visual features are added to the image-token states
// after the first decoder layers.
#pragma once

#include <torch/torch.h>

#include <cstdint>
#include <vector>

#include "model/config.h"

namespace stwam {

// Scaled dot-product attention over [B, H, L, d] tensors. `mask` is undefined (everything visible) or
// bool, broadcastable to [B, H, Lq, Lk], true = may attend; every query must see at least one key.
// Softmax in float32. Uses SDPA on LibTorch >= 2.
torch::Tensor Qwen3VlAttend(const torch::Tensor& q, const torch::Tensor& k, const torch::Tensor& v,
                            const torch::Tensor& mask);

// Qwen3's RMSNorm: statistics in float32, the normalised value cast back before the scale.
class Qwen3RmsNormImpl : public torch::nn::Module {
 public:
  Qwen3RmsNormImpl(int64_t dim, double eps);
  torch::Tensor forward(const torch::Tensor& x);
  torch::Tensor weight;

 private:
  double eps_;
};
TORCH_MODULE(Qwen3RmsNorm);

// The rotary angle table of interleaved M-RoPE: position_ids [3, B, L] (t, h, w) -> [B, L, head_dim/2]
// float32 angles, frequency j using axis h when j % 3 == 1 and j < 3 * section[1], w when j % 3 == 2
// and j < 3 * section[2], t otherwise; inv_freq_j = theta^(-2j / head_dim).
torch::Tensor InterleavedMropeAngles(const torch::Tensor& position_ids, int64_t head_dim, double theta,
                                     const std::vector<int>& section);

class Qwen3VlTextDecoderImpl : public torch::nn::Module {
 public:
  explicit Qwen3VlTextDecoderImpl(const VlmConfig& config);

  // embeds [B, L, hidden], position_ids [3, B, L] int64, mask [B, 1, L, L] bool (true = may attend),
  // deepstack: one [B, image_tokens, hidden] tensor per injected layer, added to positions
  // [image_offset, image_offset + image_tokens) after decoder layer i. Returns the final-norm hidden
  // states [B, L, hidden] in the weights' dtype.
  torch::Tensor forward(const torch::Tensor& embeds, const torch::Tensor& position_ids, const torch::Tensor& mask,
                        const std::vector<torch::Tensor>& deepstack = {}, int64_t image_offset = 0);

  torch::nn::Embedding embed_tokens{nullptr};
  torch::nn::ModuleList layers{nullptr};
  Qwen3RmsNorm norm{nullptr};

 private:
  VlmConfig config_;
};
TORCH_MODULE(Qwen3VlTextDecoder);

}  // namespace stwam
