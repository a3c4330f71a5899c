// The static prefix K/V cache: per-layer keys and values of the current-frame VAE and DINO tokens.
// The prefix never attends to action tokens, so its K/V are the same for every denoising step;
// they are computed once per query (prefill) and reused by all steps. Exact, not an approximation.
#pragma once

#include <torch/torch.h>

#include <vector>

namespace stwam {

class StaticPrefixCache {
 public:
  // Records layer `layers()`'s keys/values, [B, S, heads*head_dim] (k after RMSNorm and RoPE).
  void Append(torch::Tensor k, torch::Tensor v);
  const torch::Tensor& k(size_t layer) const { return k_.at(layer); }
  const torch::Tensor& v(size_t layer) const { return v_.at(layer); }
  size_t layers() const { return k_.size(); }
  // Prefix length S (0 when empty).
  int64_t length() const { return k_.empty() ? 0 : k_[0].size(1); }
  // Memory held, for metrics and sizing.
  int64_t bytes() const;

 private:
  std::vector<torch::Tensor> k_, v_;
};

}  // namespace stwam
