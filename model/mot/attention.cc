#include "model/mot/attention.h"

#include <ATen/Parallel.h>
#include <torch/version.h>

#include <cmath>
#include <limits>

namespace stwam {

namespace {

#if TORCH_VERSION_MAJOR < 2
// LibTorch 1.x has no fused attention, and without MKL its CPU bmm runs the (batch, head) GEMMs one
// after another on one core. At the experts' sizes (tens of tokens, 32-wide heads) a GEMM costs
// about its dispatch, so each (batch, head) runs its two GEMMs and its softmax as one task, the
// tasks spread over the intra-op threads, reading q/k/v and writing the result in the
// [B, S, heads*head_dim] layout (BLAS takes the head slices as strided matrices: no transposes).
// at::parallel_for is inline OpenMP code, so this file is compiled with OpenMP (model/CMakeLists.txt).
bool HeadParallelApplies(const torch::Tensor& q, const torch::Tensor& k, const torch::Tensor& v) {
  auto plain = [](const torch::Tensor& x) {
    return x.device().is_cpu() && x.scalar_type() == torch::kFloat32 && x.dim() == 3 && x.stride(-1) == 1;
  };
  return plain(q) && plain(k) && plain(v) && !torch::GradMode::is_enabled();
}

// `bias`: an additive float mask [Bm, Hm, Sq or 1, Sk] (Bm 1 or B, Hm 1 or heads), or undefined.
torch::Tensor HeadParallelAttention(const torch::Tensor& q, const torch::Tensor& k, const torch::Tensor& v,
                                    int64_t num_heads, const torch::Tensor& bias) {
  const auto batch = q.size(0);
  const auto head_dim = q.size(2) / num_heads;
  const double scale = 1.0 / std::sqrt(static_cast<double>(head_dim));
  auto out = torch::empty({batch, q.size(1), num_heads * head_dim}, q.options());
  const bool inference = c10::InferenceMode::is_enabled();
  at::parallel_for(0, batch * num_heads, 1, [&](int64_t begin, int64_t end) {
    c10::InferenceMode inference_mode(inference);  // Thread-local state: the pool threads lack it.
    torch::NoGradGuard no_grad;
    for (int64_t task = begin; task < end; ++task) {
      const int64_t i = task / num_heads, h = task % num_heads;
      auto head = [&](const torch::Tensor& x) { return x[i].narrow(1, h * head_dim, head_dim); };
      const auto kt = head(k).t();
      auto scores = bias.defined()
                        ? at::addmm(bias[bias.size(0) == 1 ? 0 : i][bias.size(1) == 1 ? 0 : h], head(q), kt, 1.0, scale)
                        : at::mm(head(q), kt).mul_(scale);
      auto out_h = head(out);
      at::mm_out(out_h, at::softmax(scores, -1), head(v));
    }
  });
  return out;
}
#endif

}  // namespace

torch::Tensor MultiHeadAttention(const torch::Tensor& q, const torch::Tensor& k, const torch::Tensor& v,
                                 int64_t num_heads, const torch::Tensor& mask) {
  const auto b = q.size(0), sq = q.size(1), sk = k.size(1);
  const auto head_dim = q.size(2) / num_heads;
  torch::Tensor m;  // [B or 1, heads or 1, Sq or 1, Sk]
  if (mask.defined()) m = mask.dim() == 2 ? mask.view({1, 1, mask.size(0), mask.size(1)}) : mask;
  if (m.defined() && m.dim() == 3) m = m.unsqueeze(1);
#if TORCH_VERSION_MAJOR < 2
  if (HeadParallelApplies(q, k, v)) {
    torch::Tensor bias;
    if (m.defined()) {
      bias =
          torch::zeros(m.sizes(), q.options()).masked_fill_(m.logical_not(), -std::numeric_limits<float>::infinity());
    }
    return HeadParallelAttention(q, k, v, num_heads, bias);
  }
#endif
  auto qh = q.view({b, sq, num_heads, head_dim}).transpose(1, 2);
  auto kh = k.view({b, sk, num_heads, head_dim}).transpose(1, 2);
  auto vh = v.view({b, sk, num_heads, head_dim}).transpose(1, 2);
#if TORCH_VERSION_MAJOR >= 2
  auto out = at::scaled_dot_product_attention(qh, kh, vh, m.defined() ? c10::optional<at::Tensor>(m) : c10::nullopt);
#else
  auto scores = torch::matmul(qh, kh.transpose(-2, -1)) * (1.0 / std::sqrt(static_cast<double>(head_dim)));
  if (m.defined()) scores = scores.masked_fill(m.logical_not(), -std::numeric_limits<float>::infinity());
  auto out = torch::matmul(torch::softmax(scores, -1), vh);
#endif
  return out.transpose(1, 2).reshape({b, sq, num_heads * head_dim});
}

}  // namespace stwam
