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
// bool, broadcastable to [B, H, Lq, Lk], true = may attend. Hidden keys get the dtype's lowest value
// added, as the reference's additive mask does, so a query that sees no key (a padded slot) averages
// all values instead of producing NaN. Softmax in float32. Uses SDPA on LibTorch >= 2.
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

// Hidden states of one decoder pass, in the weights' dtype.
struct Qwen3VlTextOutput {
  torch::Tensor last_hidden_state;  // [B, L, hidden] after the final RMSNorm.
  torch::Tensor prenorm;            // [B, L, hidden] the last layer's output (the final norm's input).
  // Only when traced: each layer's output before its DeepStack feature is added.
  std::vector<torch::Tensor> layer_outputs;
};

class Qwen3VlTextDecoderImpl : public torch::nn::Module {
 public:
  explicit Qwen3VlTextDecoderImpl(const VlmConfig& config);

  // embeds [B, L, hidden], position_ids [3, B, L] int64, mask [B, 1, L, L] bool (true = may attend).
  // deepstack: one [image_tokens, hidden] tensor per injected layer, added after decoder layer i to
  // the rows where image_mask [B, L] (bool) is true, in row-major order over (batch, position).
  Qwen3VlTextOutput forward(const torch::Tensor& embeds, const torch::Tensor& position_ids, const torch::Tensor& mask,
                            const std::vector<torch::Tensor>& deepstack = {},
                            const torch::Tensor& image_mask = torch::Tensor(), bool trace = false);

  torch::nn::Embedding embed_tokens{nullptr};
  torch::nn::ModuleList layers{nullptr};
  Qwen3RmsNorm norm{nullptr};

 private:
  VlmConfig config_;
};
TORCH_MODULE(Qwen3VlTextDecoder);

}  // namespace stwam
