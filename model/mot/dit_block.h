// One transformer layer of an expert. In the Mixture-of-Transformers the layer is split in two:
// each expert computes its own q/k/v (BeginLayer), one joint attention runs over all experts'
// tokens, then each expert finishes its layer with its own weights (FinishLayer).
#pragma once

#include <torch/torch.h>

#include "model/mot/layers.h"

namespace stwam {

// The six modulation chunks of a layer, each broadcastable to the expert's tokens [B, S, hidden].
// The gains are 1 + the official scale chunks: what multiplies the normalised input.
struct LayerModulation {
  torch::Tensor shift_msa, gain_msa, gate_msa, shift_mlp, gain_mlp, gate_mlp;
};

// q/k/v of one expert for the joint attention: [B, S, heads*head_dim], q and k RMS-normalised
// and rotated.
struct AttentionInputs {
  torch::Tensor q, k, v;
};

// Context of the cross-attention, projected once and reused by every call that shares it (e.g.
// all denoising steps of the action expert): K after RMSNorm, V, and an optional bool mask [B, L].
struct CrossAttentionContext {
  torch::Tensor k, v, mask;
};

class DiTBlockImpl : public torch::nn::Module {
 public:
  DiTBlockImpl(int64_t hidden_dim, int64_t ffn_dim, int64_t num_heads, int64_t head_dim, double eps);

  // Splits `t_mod` ([B, 6, hidden] per sample or [B, S, 6, hidden] per token) plus this block's
  // learned modulation into the six chunks.
  LayerModulation SplitModulation(const torch::Tensor& t_mod) const;

  AttentionInputs BeginLayer(const torch::Tensor& x, const LayerModulation& mod, const RopeTable& rope);

  // Projects an embedded context [B, L, hidden] to cross-attention K/V for this layer.
  CrossAttentionContext ProjectContext(const torch::Tensor& context, const torch::Tensor& mask);

  // x + gate * o(attention) -> + cross-attention -> + gate * ffn. `attention` is this expert's
  // slice of the joint attention output [B, S, heads*head_dim].
  torch::Tensor FinishLayer(const torch::Tensor& x, const torch::Tensor& attention, const LayerModulation& mod,
                            const CrossAttentionContext& context);

  int64_t num_heads() const { return num_heads_; }

 private:
  int64_t num_heads_;
  double eps_;
  AttentionProjections self_attn_{nullptr}, cross_attn_{nullptr};
  torch::nn::LayerNorm norm3_{nullptr};
  Mlp ffn_{nullptr};
  torch::Tensor modulation_;
};
TORCH_MODULE(DiTBlock);

}  // namespace stwam
