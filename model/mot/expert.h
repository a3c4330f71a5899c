// The pieces every Mixture-of-Transformers expert owns: timestep embedding and projection, the
// context embedding, and its stack of DiT blocks. The three experts (video, semantic, action)
// add their own token embedding and output head on top.
#pragma once

#include <torch/torch.h>

#include <vector>

#include "model/config.h"
#include "model/mot/dit_block.h"

namespace stwam {

// Everything an expert contributes to one joint forward pass.
struct ExpertState {
  torch::Tensor tokens;                        // [B, S, hidden]
  torch::Tensor t_emb;                         // Timestep embedding for the head: [B, hidden] or [B, S, hidden].
  torch::Tensor t_mod;                         // Layer modulation input: [B, 6, hidden] or [B, S, 6, hidden].
  RopeTable rope;                              // [S, head_dim/2] on the tokens' device.
  std::vector<CrossAttentionContext> context;  // Per layer.
  // Per layer, when the caller computed them ahead (the flow steps' timesteps are known before the
  // loop); empty = each layer splits t_mod itself.
  std::vector<LayerModulation> layer_mods;
};

class ExpertImpl : public torch::nn::Module {
 public:
  ExpertImpl(const ExpertConfig& expert, const MoTConfig& mot);

  // Timestep embedding of `timesteps` ([B] per sample or [B, S] per token, any float dtype):
  // fills state->t_emb and state->t_mod in the module's dtype.
  void EmbedTimesteps(const torch::Tensor& timesteps, ExpertState* state);

  // Embeds `context` [B, L, text_dim] and projects it to every layer's cross-attention K/V.
  // `mask` is an optional bool [B, L] (true = visible). Fills state->context.
  void EmbedContext(const torch::Tensor& context, const torch::Tensor& mask, ExpertState* state);

  DiTBlockImpl& block(size_t layer) { return *blocks_[layer]; }
  size_t num_layers() const { return blocks_.size(); }
  const ExpertConfig& expert_config() const { return expert_; }
  const MoTConfig& mot_config() const { return mot_; }

 protected:
  ExpertConfig expert_;
  MoTConfig mot_;
  Mlp text_embedding_{nullptr}, time_embedding_{nullptr};
  TimeProjection time_projection_{nullptr};
  std::vector<DiTBlock> blocks_;
};

// LayerNorm -> modulate with (head.modulation + t) -> Linear; used by the video and semantic heads.
class ModulatedHeadImpl : public torch::nn::Module {
 public:
  ModulatedHeadImpl(int64_t hidden_dim, int64_t out_dim, double eps);
  // x [B, S, hidden], t [B, S, hidden] (per token) or [B, hidden] -> [B, S, out_dim].
  torch::Tensor forward(const torch::Tensor& x, const torch::Tensor& t);

 private:
  double eps_;
  torch::nn::Linear head_{nullptr};
  torch::Tensor modulation_;
};
TORCH_MODULE(ModulatedHead);

}  // namespace stwam
