// The video expert (Wan2.2-TI2V DiT) over VAE latent tokens.
#pragma once

#include "model/mot/expert.h"

namespace stwam {

// Token grid of a patchified latent video.
struct TokenGrid {
  int64_t frames = 0, height = 0, width = 0;
  int64_t TokensPerFrame() const { return height * width; }
  int64_t Tokens() const { return frames * height * width; }
};

// Per-token timesteps [B, frames * tokens_per_frame] from per-sample `t` [B], with frame 0 forced to
// t = 0: the current frame is a clean condition (official pre_dit "fuse" mode).
torch::Tensor FrameTimesteps(const torch::Tensor& t, int64_t frames, int64_t tokens_per_frame);

class VideoExpertImpl : public ExpertImpl {
 public:
  VideoExpertImpl(const ExpertConfig& expert, const MoTConfig& mot);

  // VAE latents [B, in_dim, F, H, W] -> tokens [B, F*h*w, hidden] in (f, h, w) order; sets *grid.
  torch::Tensor EmbedLatents(const torch::Tensor& latents, TokenGrid* grid);
  RopeTable Rope(const TokenGrid& grid) const;
  // Output tokens -> predicted velocity [B, out_dim, F, H, W] (training only).
  torch::Tensor Head(const torch::Tensor& tokens, const torch::Tensor& t_emb, const TokenGrid& grid);

 private:
  torch::nn::Conv3d patch_embedding_{nullptr};
  ModulatedHead head_{nullptr};
};
TORCH_MODULE(VideoExpert);

}  // namespace stwam
