#include "model/encoders/qwen3_vl/image_processor.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>

namespace stwam {

std::pair<int64_t, int64_t> SmartResize(int64_t height, int64_t width, int64_t factor, int64_t min_pixels,
                                        int64_t max_pixels) {
  if (height < 1 || width < 1) {
    throw std::invalid_argument("image height " + std::to_string(height) + " and width " + std::to_string(width) +
                                " must both be positive");
  }
  if (static_cast<double>(std::max(height, width)) / static_cast<double>(std::min(height, width)) > 200.0) {
    throw std::invalid_argument("image aspect ratio must be <= 200");
  }
  const double f = static_cast<double>(factor);
  // Python's round() is round-half-to-even; std::nearbyint under the default rounding mode is too.
  auto round_by = [f](double v) { return static_cast<int64_t>(std::nearbyint(v / f)) * static_cast<int64_t>(f); };
  auto floor_by = [f](double v) { return static_cast<int64_t>(std::floor(v / f)) * static_cast<int64_t>(f); };
  auto ceil_by = [f](double v) { return static_cast<int64_t>(std::ceil(v / f)) * static_cast<int64_t>(f); };
  const double h = static_cast<double>(height), w = static_cast<double>(width);
  int64_t h_bar = round_by(h), w_bar = round_by(w);
  if (h_bar * w_bar > max_pixels) {
    const double beta = std::sqrt(h * w / static_cast<double>(max_pixels));
    h_bar = std::max(factor, floor_by(h / beta));
    w_bar = std::max(factor, floor_by(w / beta));
  } else if (h_bar * w_bar < min_pixels) {
    const double beta = std::sqrt(static_cast<double>(min_pixels) / (h * w));
    h_bar = ceil_by(h * beta);
    w_bar = ceil_by(w * beta);
  }
  return {h_bar, w_bar};
}

Qwen3VlImages PreprocessQwen3VlImages(const torch::Tensor& images, const VlmConfig& config) {
  if (!images.defined() || images.dim() != 4 || images.size(1) != 3 || !images.is_floating_point()) {
    throw std::invalid_argument("Qwen3-VL images must be a floating-point [B, 3, H, W] tensor");
  }
  const int64_t p = config.patch_size, m = config.spatial_merge_size, tp = config.temporal_patch_size;
  Qwen3VlImages out;
  std::tie(out.resized_height, out.resized_width) =
      SmartResize(images.size(2), images.size(3), p * m, config.min_pixels, config.max_pixels);
  torch::NoGradGuard no_grad;
  // The official code hands PIL images to the processor: round([-1,1] -> [0,255]) to uint8 first.
  auto x = ((images.to(torch::kFloat32).clamp(-1.0, 1.0) + 1.0) * 127.5).round();
  if (out.resized_height != images.size(2) || out.resized_width != images.size(3)) {
    // torchvision's bicubic antialiased resize of a uint8 tensor: computed in float, rounded back.
    namespace F = torch::nn::functional;
    x = F::interpolate(x, F::InterpolateFuncOptions()
                              .size(std::vector<int64_t>{out.resized_height, out.resized_width})
                              .mode(torch::kBicubic)
                              .align_corners(false)
                              .antialias(true))
            .round()
            .clamp(0.0, 255.0);
  }
  x = (x / 255.0 - 0.5) / 0.5;
  const int64_t b = x.size(0), c = x.size(1);
  out.grid_t = 1;  // One image, repeated over the temporal patch.
  out.grid_h = out.resized_height / p;
  out.grid_w = out.resized_width / p;
  auto frames = x.unsqueeze(1).expand({b, tp, c, out.resized_height, out.resized_width});
  auto patches = frames.reshape({b, out.grid_t, tp, c, out.grid_h / m, m, p, out.grid_w / m, m, p})
                     .permute({0, 1, 4, 7, 5, 8, 3, 2, 6, 9});
  out.pixel_values = patches.reshape({b, out.grid_t * out.grid_h * out.grid_w, c * tp * p * p}).contiguous();
  return out;
}

Qwen3VlImage PreprocessQwen3VlImage(const torch::Tensor& image, const VlmConfig& config) {
  if (!image.defined() || image.dim() != 3 || image.size(0) != 3) {
    throw std::invalid_argument("a Qwen3-VL image must be a floating-point [3, H, W] tensor");
  }
  auto batch = PreprocessQwen3VlImages(image.unsqueeze(0), config);
  return {batch.pixel_values[0], Qwen3VlGrid{batch.grid_t, batch.grid_h, batch.grid_w}};
}

}  // namespace stwam
