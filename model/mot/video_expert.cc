#include "model/mot/video_expert.h"

namespace stwam {

torch::Tensor FrameTimesteps(const torch::Tensor& t, int64_t frames, int64_t tokens_per_frame) {
  auto per_token = t.view({-1, 1, 1}).expand({t.size(0), frames, tokens_per_frame}).clone();
  per_token.select(1, 0).zero_();
  return per_token.reshape({t.size(0), frames * tokens_per_frame});
}

VideoExpertImpl::VideoExpertImpl(const ExpertConfig& expert, const MoTConfig& mot) : ExpertImpl(expert, mot) {
  const auto& p = expert.patch_size;
  patch_embedding_ = register_module(
      "patch_embedding",
      torch::nn::Conv3d(
          torch::nn::Conv3dOptions(expert.in_dim, expert.hidden_dim, {p[0], p[1], p[2]}).stride({p[0], p[1], p[2]})));
  head_ = register_module("head", ModulatedHead(expert.hidden_dim, expert.out_dim * p[0] * p[1] * p[2], mot.eps));
}

torch::Tensor VideoExpertImpl::EmbedLatents(const torch::Tensor& latents, TokenGrid* grid) {
  auto x = patch_embedding_->forward(latents);  // [B, D, f, h, w]
  *grid = {x.size(2), x.size(3), x.size(4)};
  return x.flatten(2).transpose(1, 2).contiguous();
}

RopeTable VideoExpertImpl::Rope(const TokenGrid& grid) const {
  return Rope3D(grid.frames, grid.height, grid.width, mot_.head_dim, mot_.rope_theta);
}

torch::Tensor VideoExpertImpl::Head(const torch::Tensor& tokens, const torch::Tensor& t_emb, const TokenGrid& grid) {
  auto x = head_->forward(tokens, t_emb);  // [B, f*h*w, px*py*pz*C]
  const auto& p = expert_.patch_size;
  const int64_t b = x.size(0), c = expert_.out_dim;
  // 'b (f h w) (x y z c) -> b c (f x) (h y) (w z)'
  x = x.view({b, grid.frames, grid.height, grid.width, p[0], p[1], p[2], c});
  x = x.permute({0, 7, 1, 4, 2, 5, 3, 6});
  return x.reshape({b, c, grid.frames * p[0], grid.height * p[1], grid.width * p[2]});
}

}  // namespace stwam
