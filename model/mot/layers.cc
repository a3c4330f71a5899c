#include "model/mot/layers.h"

#include <torch/version.h>

#include <cmath>

namespace stwam {

RmsNormImpl::RmsNormImpl(int64_t dim, double eps) : eps_(eps) {
  weight_ = register_parameter("weight", torch::ones({dim}));
}

torch::Tensor RmsNormImpl::forward(const torch::Tensor& x) {
  // Few kernels: this runs three times per layer and flow step on a few dozen tokens, where each
  // dispatch costs more than its arithmetic. add_ on the fresh mean is autograd-safe.
  const bool f32 = x.scalar_type() == torch::kFloat32;
  const auto xf = f32 ? x : x.to(torch::kFloat32);
  auto normed = xf * torch::rsqrt(xf.square().mean(-1, /*keepdim=*/true).add_(eps_));
  return (f32 ? normed : normed.to(x.scalar_type())) * weight_;
}

namespace {

// The tanh approximation of GELU written as x * sigmoid(2u), u = sqrt(2/pi) (x + 0.044715 x^3), which
// equals 0.5 x (1 + tanh u). On the CPU LibTorch's fused tanh-GELU kernel is 2-4x slower than these
// four kernels (measured on [32, 256] float32: 21 vs 9 us); the results agree to a few float32 ulps.
// Float32 without autograd only: the in-place steps would break autograd's saved tensors, and
// reduced precision would round the intermediate steps.
torch::Tensor FastGeluTanh(const torch::Tensor& x) {
  if (!x.device().is_cpu() || x.scalar_type() != torch::kFloat32 || torch::GradMode::is_enabled()) {
    return torch::gelu(x, "tanh");
  }
  auto t = torch::addcmul(x, x.square(), x, 0.044715);
  t.mul_(1.5957691216057308).sigmoid_();
  return t.mul_(x);
}

}  // namespace

MlpImpl::MlpImpl(int64_t in_dim, int64_t hidden_dim, int64_t out_dim, Activation activation) : activation_(activation) {
  fc0_ = register_module("0", torch::nn::Linear(in_dim, hidden_dim));
  fc2_ = register_module("2", torch::nn::Linear(hidden_dim, out_dim));
}

torch::Tensor MlpImpl::forward(const torch::Tensor& x) {
  auto h = Project(fc0_, x);
  h = activation_ == Activation::kGeluTanh ? FastGeluTanh(h) : torch::silu(h);
  return Project(fc2_, h);
}

TimeProjectionImpl::TimeProjectionImpl(int64_t hidden_dim, int64_t chunks) {
  fc1_ = register_module("1", torch::nn::Linear(hidden_dim, hidden_dim * chunks));
}

torch::Tensor TimeProjectionImpl::forward(const torch::Tensor& t) { return Project(fc1_, torch::silu(t)); }

AttentionProjectionsImpl::AttentionProjectionsImpl(int64_t hidden_dim, int64_t num_heads, int64_t head_dim,
                                                   double eps) {
  const int64_t attn_dim = num_heads * head_dim;
  q = register_module("q", torch::nn::Linear(hidden_dim, attn_dim));
  k = register_module("k", torch::nn::Linear(hidden_dim, attn_dim));
  v = register_module("v", torch::nn::Linear(hidden_dim, attn_dim));
  o = register_module("o", torch::nn::Linear(attn_dim, hidden_dim));
  norm_q = register_module("norm_q", RmsNorm(attn_dim, eps));
  norm_k = register_module("norm_k", RmsNorm(attn_dim, eps));
}

torch::Tensor Project(const torch::nn::Linear& linear, const torch::Tensor& x) {
  return torch::linear(x, linear->weight, linear->bias);
}

torch::Tensor Modulate(const torch::Tensor& x, const torch::Tensor& shift, const torch::Tensor& gain) {
  return torch::addcmul(shift, x, gain);
}

torch::Tensor PlainLayerNorm(const torch::Tensor& x, double eps) {
  return torch::layer_norm(x, {x.size(-1)}, /*weight=*/{}, /*bias=*/{}, eps);
}

torch::Tensor SinusoidalEmbedding(int64_t dim, const torch::Tensor& positions) {
  const int64_t half = dim / 2;
  auto opts = torch::TensorOptions().dtype(torch::kFloat64).device(positions.device());
  auto freqs = torch::pow(10000.0, -torch::arange(half, opts).div(static_cast<double>(half)));
  auto sinusoid = torch::outer(positions.to(torch::kFloat64).reshape({-1}), freqs);
  auto emb = torch::cat({torch::cos(sinusoid), torch::sin(sinusoid)}, 1);
  return emb.to(positions.scalar_type());
}

namespace {

// Angles pos * theta^(-2i/dim) for i < dim/2, float64 [length, dim/2].
torch::Tensor RopeAngles(int64_t length, int64_t dim, double theta) {
  auto f64 = torch::TensorOptions().dtype(torch::kFloat64);
  auto exponent = torch::arange(0, dim, 2, f64).slice(0, 0, dim / 2) / static_cast<double>(dim);
  auto inv_freq = 1.0 / torch::pow(theta, exponent);
  return torch::outer(torch::arange(length, f64), inv_freq);
}

RopeTable RopeFromAngles(const torch::Tensor& angles) {
  RopeTable t{torch::cos(angles).to(torch::kFloat32), torch::sin(angles).to(torch::kFloat32), {}};
  t.cis = torch::complex(t.cos, t.sin);
  return t;
}

}  // namespace

RopeTable Rope1D(int64_t length, int64_t head_dim, double theta) {
  auto angles = RopeAngles(length, head_dim, theta);
  return RopeFromAngles(angles);
}

RopeTable Rope3D(int64_t frames, int64_t height, int64_t width, int64_t head_dim, double theta) {
  const int64_t hw_dim = head_dim / 3;
  const int64_t f_dim = head_dim - 2 * hw_dim;
  auto af = RopeAngles(frames, f_dim, theta).view({frames, 1, 1, -1}).expand({frames, height, width, -1});
  auto ah = RopeAngles(height, hw_dim, theta).view({1, height, 1, -1}).expand({frames, height, width, -1});
  auto aw = RopeAngles(width, hw_dim, theta).view({1, 1, width, -1}).expand({frames, height, width, -1});
  auto angles = torch::cat({af, ah, aw}, -1).reshape({frames * height * width, head_dim / 2});
  return RopeFromAngles(angles);
}

torch::Tensor ApplyRope(const torch::Tensor& x, const RopeTable& rope, int64_t num_heads) {
  // A channel pair (even, odd) is the complex number even + i odd, and the rotation one complex
  // product: (even cos - odd sin) + i (even sin + odd cos). One kernel instead of a dozen small ones
  // (the action expert runs this twice per layer and flow step).
  const auto b = x.size(0), s = x.size(1);
  auto xc = torch::view_as_complex(x.to(torch::kFloat32).contiguous().view({b, s, num_heads, -1, 2}));
  return torch::view_as_real(xc * rope.cis.view({1, s, 1, -1})).view({b, s, -1}).to(x.scalar_type());
}

}  // namespace stwam
