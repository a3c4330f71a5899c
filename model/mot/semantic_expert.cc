#include "model/mot/semantic_expert.h"

#include <stdexcept>

namespace stwam {

SemanticExpertImpl::SemanticExpertImpl(const ExpertConfig& expert, const MoTConfig& mot) : ExpertImpl(expert, mot) {
  if (expert.patch_size != std::array<int, 3>{1, 1, 1}) {
    throw std::invalid_argument("semantic expert: only patch_size [1,1,1] is supported");
  }
  input_projection_ = register_module("input_projection", torch::nn::Linear(expert.in_dim, expert.hidden_dim));
  head_ = register_module("head", ModulatedHead(expert.hidden_dim, expert.out_dim, mot.eps));
}

torch::Tensor SemanticExpertImpl::EmbedLatents(const torch::Tensor& latents, TokenGrid* grid) {
  *grid = {latents.size(2), latents.size(3), latents.size(4)};
  return input_projection_->forward(latents.flatten(2).transpose(1, 2));
}

RopeTable SemanticExpertImpl::Rope(const TokenGrid& grid) const {
  return Rope3D(grid.frames, grid.height, grid.width, mot_.head_dim, mot_.rope_theta);
}

torch::Tensor SemanticExpertImpl::Head(const torch::Tensor& tokens, const torch::Tensor& t_emb, const TokenGrid& grid) {
  auto x = head_->forward(tokens, t_emb);  // [B, T*h*w, dino_dim]
  return x.transpose(1, 2).reshape({x.size(0), x.size(2), grid.frames, grid.height, grid.width});
}

}  // namespace stwam
