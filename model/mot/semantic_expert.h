// The semantic expert (DINO-space video DiT) over DINOv3 patch-feature tokens.
#pragma once

#include "model/mot/video_expert.h"

namespace stwam {

class SemanticExpertImpl : public ExpertImpl {
 public:
  // Only latent_patch_size (1, 1, 1) ("flat" mode, as released) is supported; throws otherwise.
  SemanticExpertImpl(const ExpertConfig& expert, const MoTConfig& mot);

  // DINO latents [B, dino_dim, T, h, w] -> tokens [B, T*h*w, hidden] in (t, h, w) order; sets *grid.
  torch::Tensor EmbedLatents(const torch::Tensor& latents, TokenGrid* grid);
  RopeTable Rope(const TokenGrid& grid) const;
  // Output tokens -> predicted velocity [B, dino_dim, T, h, w] (training only).
  torch::Tensor Head(const torch::Tensor& tokens, const torch::Tensor& t_emb, const TokenGrid& grid);

 private:
  torch::nn::Linear input_projection_{nullptr};
  ModulatedHead head_{nullptr};
};
TORCH_MODULE(SemanticExpert);

}  // namespace stwam
