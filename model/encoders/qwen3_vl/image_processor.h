// Qwen3-VL image preprocessing, equivalent to the Hugging Face Qwen2-VL fast image processor that the
// official ST-WAM code runs: [-1,1] tensor -> uint8 pixels (as its PIL conversion does) -> bicubic
// antialiased resize to the "smart" size (multiples of patch_size * spatial_merge_size, pixel count
// within [min_pixels, max_pixels]) -> rescale 1/255 and mean/std 0.5 -> one image repeated to
// temporal_patch_size frames -> flattened patches in the merge-block order the vision tower expects.
#pragma once

#include <torch/torch.h>

#include <cstdint>
#include <utility>

#include "model/config.h"
#include "model/encoders/qwen3_vl/vision_tower.h"

namespace stwam {

// Qwen2-VL's smart_resize: round each side to a multiple of `factor`; if the area exceeds
// max_pixels (or falls below min_pixels) scale both sides by the same factor, rounding down (up) to
// multiples of `factor`, a side never going below `factor` when rounding down. Returns {height,
// width}. Throws std::invalid_argument for a non-positive side or an aspect ratio > 200, as the
// reference does.
std::pair<int64_t, int64_t> SmartResize(int64_t height, int64_t width, int64_t factor, int64_t min_pixels,
                                        int64_t max_pixels);

struct Qwen3VlImages {
  // [B, grid_t * grid_h * grid_w, 3 * temporal_patch_size * patch_size^2] float32 on the input's device.
  // Rows are ordered (t, h / merge, w / merge, h % merge, w % merge); columns (channel, t, y, x).
  torch::Tensor pixel_values;
  int64_t grid_t = 1, grid_h = 0, grid_w = 0;  // In patches.
  int64_t resized_height = 0, resized_width = 0;
};

// Preprocesses a batch of images [B, 3, H, W] in [-1, 1] (any float dtype/device; all share H x W, so
// all get the same grid). Throws std::invalid_argument for a wrong shape or size.
Qwen3VlImages PreprocessQwen3VlImages(const torch::Tensor& images, const VlmConfig& config);

// One image [3, H, W] in [-1, 1] as the vision tower takes it (Qwen3VlVisionTowerImpl::forward).
struct Qwen3VlImage {
  torch::Tensor pixel_values;  // [grid.Patches(), 3 * temporal_patch_size * patch_size^2] float32.
  Qwen3VlGrid grid;
};
Qwen3VlImage PreprocessQwen3VlImage(const torch::Tensor& image, const VlmConfig& config);

}  // namespace stwam
