// The Qwen3-VL vision tower (Hugging Face `model.visual.*` names): Conv3d patch embedding (patch x patch
// x temporal_patch), bilinearly interpolated learned position embeddings, 2D rotary attention blocks,
// a 2x2 patch merger into the text width, and DeepStack mergers on selected intermediate layers.
#pragma once

#include <torch/torch.h>

#include <cstdint>
#include <vector>

#include "model/config.h"

namespace stwam {

// Row/column of each patch in the processor's merge-block order for a grid_h x grid_w grid (t = 1):
// [grid_h * grid_w, 2] int64, row-major over (h / merge, w / merge, h % merge, w % merge).
torch::Tensor MergeOrderCoordinates(int64_t grid_h, int64_t grid_w, int64_t merge);

// Bilinear interpolation of the side x side position grid onto grid_h x grid_w (Qwen3-VL's
// fast_pos_embed_interpolate): four [grid_h * grid_w] corner index rows (int64, into the side*side
// table, in row-major patch order) and their float32 weights. Returns {indices [4, N], weights [4, N]}.
std::pair<torch::Tensor, torch::Tensor> PositionInterpolation(int64_t grid_h, int64_t grid_w, int64_t side);

// Output of the tower for a batch of same-sized images.
struct Qwen3VlVisionOutput {
  torch::Tensor embeds;                  // [B, tokens, hidden_dim], tokens = grid_t * grid_h * grid_w / merge^2.
  std::vector<torch::Tensor> deepstack;  // One [B, tokens, hidden_dim] per deepstack layer, in order.
};

class Qwen3VlVisionTowerImpl : public torch::nn::Module {
 public:
  explicit Qwen3VlVisionTowerImpl(const VlmConfig& config);

  // pixel_values [B, N, 3 * temporal_patch * patch^2] as PreprocessQwen3VlImages lays them out
  // (N = grid_t * grid_h * grid_w); each image attends only to itself. Computes in the weights' dtype.
  Qwen3VlVisionOutput forward(const torch::Tensor& pixel_values, int64_t grid_t, int64_t grid_h, int64_t grid_w);

  // The 2D rotary table for a grid in merge order: [N, head_dim / 2] float32 angles (row frequencies
  // then column frequencies, theta 10000).
  torch::Tensor RotaryAngles(int64_t grid_h, int64_t grid_w) const;

  torch::nn::Module* patch_embed = nullptr;
  torch::nn::Conv3d proj{nullptr};  // patch_embed.proj
  torch::nn::Embedding pos_embed{nullptr};
  torch::nn::ModuleList blocks{nullptr};
  torch::nn::ModuleList deepstack_merger_list{nullptr};

 private:
  VlmConfig config_;
  std::shared_ptr<torch::nn::Module> merger_;
};
TORCH_MODULE(Qwen3VlVisionTower);

}  // namespace stwam
