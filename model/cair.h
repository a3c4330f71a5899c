// CAIR (ST-WAM's QwenDINOHistoryActionAdapter): turns the vision-language model's hidden states of
// [current image, prompt] and the DINO latents of a few past frames into a handful of "intent" tokens
// that are appended to the action expert's context. Only the trainable adapter lives here; the VLM is
// behind model/vision_language.h.
//
//   vlm_hidden -> qwen_in -> qwen_attn(queries, keys = VLM tokens, key padding mask) = resampled
//   history    -> history_in + history_time_embed[t]                                = history tokens
//   x = resampled; per fusion layer: x += attn(q_norm(x), h_norm(history)); x += ffn(x)
//   intent = out(out_norm(x))
#pragma once

#include <torch/torch.h>

#include <cstdint>
#include <string>
#include <vector>

#include "model/config.h"
#include "model/io/tensor_map.h"

namespace stwam {

// Multi-head attention with PyTorch's nn.MultiheadAttention parameter layout (in_proj_weight rows
// q|k|v, in_proj_bias, out_proj), batch-first, no dropout, scale 1/sqrt(head_dim).
class CairAttentionImpl : public torch::nn::Module {
 public:
  CairAttentionImpl(int embed_dim, int num_heads);

  // query [B,Lq,E] (or [Lq,E], shared by the whole batch), key/value [B,Lk,E];
  // key_padding_mask [B,Lk] bool with true = ignore that key, or undefined. Returns [B,Lq,E].
  // Softmax runs in float32. A row whose keys are all ignored gives NaN (as in PyTorch).
  torch::Tensor Forward(const torch::Tensor& query, const torch::Tensor& key_value,
                        const torch::Tensor& key_padding_mask = {});

  torch::Tensor in_proj_weight, in_proj_bias;
  torch::nn::Linear out_proj{nullptr};

 private:
  int64_t embed_dim_, num_heads_;
};
TORCH_MODULE(CairAttention);

// One fusion layer: names q_norm, h_norm, attn, ffn.{0 LayerNorm, 1 Linear E->4E, 2 SiLU, 3 Linear 4E->E}.
class CairFusionLayerImpl : public torch::nn::Module {
 public:
  CairFusionLayerImpl(int embed_dim, int num_heads, double eps);

  // x [B,N,E] += attn(q_norm(x), h_norm(history [B,S,E])); x += ffn(x).
  torch::Tensor Forward(const torch::Tensor& x, const torch::Tensor& history);

  torch::nn::LayerNorm q_norm{nullptr}, h_norm{nullptr};
  CairAttention attn{nullptr};
  torch::nn::Sequential ffn{nullptr};

 private:
  double eps_;
  torch::nn::LayerNorm ffn_norm_{nullptr};
  torch::nn::Linear ffn_fc1_{nullptr}, ffn_fc2_{nullptr};
};
TORCH_MODULE(CairFusionLayer);

// Optional intermediates of CairAdapterImpl::Forward, for tests and diagnostics.
struct CairIntermediates {
  torch::Tensor qwen_resampled_tokens;  // [B, num_output_tokens, resampler_dim]
  torch::Tensor history_tokens;         // [B, T*h*w, resampler_dim], ordered (t, h, w)
};

class CairAdapterImpl : public torch::nn::Module {
 public:
  // `history_frames` is the number of rows of the learned time embedding (the official
  // max_history_frames, normally the number of history offsets). `config.enabled` is not consulted:
  // whether to build the adapter at all is the caller's decision. Throws std::invalid_argument for a
  // non-positive size or a resampler_dim not divisible by num_heads.
  CairAdapterImpl(const CairConfig& config, int dino_dim, int text_dim, int history_frames);

  // vlm_hidden [B,Lq,vlm_dim] (any float dtype/device; cast to the weights'), vlm_mask [B,Lq] bool or
  // integer with true/1 = real token (the padding side does not matter and padded slots' contents are
  // ignored), history_dino [B,dino_dim,T,h,w] with 1 <= T <= history_frames, frame t using time
  // embedding row t (row 0 = the oldest offset). Returns intent tokens [B,num_output_tokens,text_dim]
  // in the weights' dtype. Throws std::invalid_argument naming the argument for a wrong shape/dtype,
  // and, when the mask is on the CPU, for a sample without any real token. `intermediates`, when not
  // null, receives the resampled and history tokens. Not thread-safe with respect to weight loading.
  torch::Tensor Forward(const torch::Tensor& vlm_hidden, const torch::Tensor& vlm_mask,
                        const torch::Tensor& history_dino, CairIntermediates* intermediates = nullptr);

  const CairConfig& config() const { return config_; }
  int dino_dim() const { return dino_dim_; }
  int text_dim() const { return text_dim_; }
  int history_frames() const { return history_frames_; }

  // Registered names equal the official adapter_state_dict() keys.
  torch::Tensor qwen_queries;
  torch::nn::Linear qwen_in{nullptr};
  CairAttention qwen_attn{nullptr};
  torch::nn::Linear history_in{nullptr};
  torch::nn::Embedding history_time_embed{nullptr};
  torch::nn::ModuleList fusion_layers{nullptr};
  torch::nn::LayerNorm out_norm{nullptr};
  torch::nn::Linear out{nullptr};

 private:
  CairConfig config_;
  int dino_dim_, text_dim_, history_frames_;
  std::vector<CairFusionLayer> layers_;  // The modules of fusion_layers, typed.
};
TORCH_MODULE(CairAdapter);

// Loads an adapter state dict (the official checkpoint's `semantic_history_encoder` payload, i.e.
// keys without that prefix) strictly: throws WeightError naming every missing, unexpected or
// mis-shaped key, prefixed with `what`.
void LoadCairWeights(CairAdapterImpl& adapter, const TensorMap& tensors, const std::string& what);

// Number of parameters CairAdapterImpl(config, dino_dim, text_dim, history_frames) has, computed
// arithmetically (nothing is allocated). Paper configuration: 36,624,384.
int64_t CairParameterCount(const CairConfig& config, int dino_dim, int text_dim, int history_frames);

// Frame indices of the history for the frame at `latest_index`: clamp(latest_index + offset,
// first_index, latest_index) for each offset, in the order of `offsets` (which is also the time
// embedding order). Throws std::invalid_argument if first_index > latest_index.
//
// This is the official inference rule: the LIBERO/RoboTwin policies append every model-input frame
// (current one last) to a buffer and pick clamp(last + offset, 0, last), so early in an episode the
// missing past frames are copies of the first frame (first_index = the episode's first frame).
// Training clamps to the episode bounds instead, clamp(idx + offset, episode_start, episode_end - 1);
// for the non-positive offsets ST-WAM uses ([-24,-16,-8,-1]) both rules give the same frames, while a
// positive offset would read a future frame in training but is clamped to the current frame here.
std::vector<int64_t> HistoryIndices(int64_t latest_index, const std::vector<int>& offsets, int64_t first_index);

}  // namespace stwam
