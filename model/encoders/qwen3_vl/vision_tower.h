// The Qwen3-VL vision tower (Hugging Face `model.visual.*` names): Conv3d patch embedding (patch x patch
// x temporal_patch), bilinearly interpolated learned position embeddings, 2D rotary attention blocks,
// a 2x2 patch merger into the text width, and DeepStack mergers on selected intermediate layers.
// Images of different sizes are packed one after another; attention never crosses an image.
#pragma once

#include <torch/torch.h>

#include <cstdint>
#include <utility>
#include <vector>

#include "model/config.h"

namespace stwam {

// The patch grid of one image (image_grid_thw): t frames x h rows x w columns of patches.
struct Qwen3VlGrid {
  int64_t t = 1, h = 0, w = 0;
  int64_t Patches() const { return t * h * w; }
  // Tokens after the merger (merge x merge patches each).
  int64_t Tokens(int64_t merge) const { return t * (h / merge) * (w / merge); }
};

// Row/column of each patch in the processor's merge-block order for a grid_h x grid_w grid (t = 1):
// [grid_h * grid_w, 2] int64, row-major over (h / merge, w / merge, h % merge, w % merge).
torch::Tensor MergeOrderCoordinates(int64_t grid_h, int64_t grid_w, int64_t merge);

// Bilinear interpolation of the side x side position grid onto grid_h x grid_w (Qwen3-VL's
// fast_pos_embed_interpolate): four [grid_h * grid_w] corner index rows (int64, into the side*side
// table, in row-major patch order) and their float32 weights. Returns {indices [4, N], weights [4, N]}.
std::pair<torch::Tensor, torch::Tensor> PositionInterpolation(int64_t grid_h, int64_t grid_w, int64_t side);

// Output of the tower for the packed images, image after image.
struct Qwen3VlVisionOutput {
  torch::Tensor embeds;                  // [tokens, hidden_dim], tokens = sum of Qwen3VlGrid::Tokens.
  std::vector<torch::Tensor> deepstack;  // One [tokens, hidden_dim] per deepstack layer, in order.
  // Filled only when forward() is asked to trace: the patch embedding, the interpolated position
  // embedding and the residual stream after each block, all [patches, vision_dim].
  torch::Tensor patch_embeds, pos_embeds;
  std::vector<torch::Tensor> block_outputs;
};

class Qwen3VlVisionTowerImpl : public torch::nn::Module {
 public:
  explicit Qwen3VlVisionTowerImpl(const VlmConfig& config);

  // pixel_values [patches, 3 * temporal_patch * patch^2] as PreprocessQwen3VlImage lays them out,
  // the images' rows concatenated in the order of `grids`. Computes in the weights' dtype. Throws
  // c10::Error when the row count or width does not match the grids.
  Qwen3VlVisionOutput forward(const torch::Tensor& pixel_values, const std::vector<Qwen3VlGrid>& grids,
                              bool trace = false);

  // The interpolated position embeddings of the packed images in merge order: [patches, vision_dim].
  torch::Tensor PositionEmbeddings(const std::vector<Qwen3VlGrid>& grids);
  // The 2D rotary table of the packed images in merge order: [patches, head_dim / 2] float32 angles
  // (row frequencies then column frequencies, theta 10000).
  torch::Tensor RotaryAngles(const std::vector<Qwen3VlGrid>& grids) const;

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
