// Softmax attention of the Mixture-of-Transformers experts.
#pragma once

#include <torch/torch.h>

namespace stwam {

// Softmax attention on [B, S, heads*head_dim] tensors with scale 1/sqrt(head_dim). `mask` is an
// optional bool [Sq, Sk], [B, Sq, Sk] or [B, heads, Sq, Sk] (true = may attend). Returns
// [B, Sq, heads*head_dim]. Thread-safe; it uses the LibTorch intra-op threads.
torch::Tensor MultiHeadAttention(const torch::Tensor& q, const torch::Tensor& k, const torch::Tensor& v,
                                 int64_t num_heads, const torch::Tensor& mask = {});

}  // namespace stwam
