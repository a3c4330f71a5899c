// Building blocks shared by the three Mixture-of-Transformers experts (Wan-style DiT pieces).
// Module and parameter names follow the official checkpoints so weights load by name.
#pragma once

#include <torch/torch.h>

#include "model/mot/attention.h"

namespace stwam {

// RMSNorm over the last dimension with a learned scale; statistics in float32 (as the official
// code does for bf16 models), result cast back to the input dtype before scaling.
class RmsNormImpl : public torch::nn::Module {
 public:
  RmsNormImpl(int64_t dim, double eps);
  torch::Tensor forward(const torch::Tensor& x);

 private:
  double eps_;
  torch::Tensor weight_;
};
TORCH_MODULE(RmsNorm);

enum class Activation { kGeluTanh, kSilu };

// Linear -> activation -> Linear, registered as children "0" and "2" (nn.Sequential layout), used
// for the FFN, the text-context embedding and the timestep embedding.
class MlpImpl : public torch::nn::Module {
 public:
  MlpImpl(int64_t in_dim, int64_t hidden_dim, int64_t out_dim, Activation activation);
  torch::Tensor forward(const torch::Tensor& x);

 private:
  torch::nn::Linear fc0_{nullptr}, fc2_{nullptr};
  Activation activation_;
};
TORCH_MODULE(Mlp);

// SiLU -> Linear(hidden, 6 * hidden), registered as child "1" (nn.Sequential layout).
class TimeProjectionImpl : public torch::nn::Module {
 public:
  TimeProjectionImpl(int64_t hidden_dim, int64_t chunks);
  torch::Tensor forward(const torch::Tensor& t);

 private:
  torch::nn::Linear fc1_{nullptr};
};
TORCH_MODULE(TimeProjection);

// q/k/v/o projections with q/k RMSNorm over the whole heads*head_dim vector. The same layout is
// used for the joint self-attention and for cross-attention to the expert's context.
class AttentionProjectionsImpl : public torch::nn::Module {
 public:
  AttentionProjectionsImpl(int64_t hidden_dim, int64_t num_heads, int64_t head_dim, double eps);
  torch::nn::Linear q{nullptr}, k{nullptr}, v{nullptr}, o{nullptr};
  RmsNorm norm_q{nullptr}, norm_k{nullptr};
};
TORCH_MODULE(AttentionProjections);

// x W^T + b of a Linear module through at::linear, which runs a 3D input as one GEMM with the bias;
// LinearImpl::forward multiplies, then adds the bias in a second kernel (about 2 us more per call at the
// experts' sizes, where a flow step makes dozens of calls). Same autograd as forward.
torch::Tensor Project(const torch::nn::Linear& linear, const torch::Tensor& x);

// x * gain + shift, in one kernel (gain = 1 + the official scale).
torch::Tensor Modulate(const torch::Tensor& x, const torch::Tensor& shift, const torch::Tensor& gain);

// LayerNorm without affine parameters over the last dimension.
torch::Tensor PlainLayerNorm(const torch::Tensor& x, double eps);

// cat[cos, sin] of position * 10000^(-i/(dim/2)), computed in float64 and cast to `positions`' dtype.
torch::Tensor SinusoidalEmbedding(int64_t dim, const torch::Tensor& positions);

// Rotary tables for adjacent-pair (complex) RoPE: cos and sin, each [S, head_dim / 2], float32.
struct RopeTable {
  torch::Tensor cos, sin;  // float32 [S, head_dim/2].
  torch::Tensor cis;       // cos + i sin (complex64), what ApplyRope multiplies by.
  RopeTable To(const torch::Device& device) const { return {cos.to(device), sin.to(device), cis.to(device)}; }
};

// 1D RoPE over positions 0..length-1 using all head_dim channels (action expert).
RopeTable Rope1D(int64_t length, int64_t head_dim, double theta);
// 3D RoPE over a (frames, h, w) token grid in (f, h, w) row-major order; channels split
// (head_dim - 2*(head_dim/3)) : head_dim/3 : head_dim/3 between frame, row and column.
RopeTable Rope3D(int64_t frames, int64_t height, int64_t width, int64_t head_dim, double theta);

// Rotates adjacent channel pairs of every head of x [B, S, heads*head_dim] by the table; math in
// float32, result in x's dtype.
torch::Tensor ApplyRope(const torch::Tensor& x, const RopeTable& rope, int64_t num_heads);

}  // namespace stwam
