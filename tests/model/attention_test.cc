#include "model/mot/attention.h"

#include <ATen/Parallel.h>
#include <gtest/gtest.h>

#include <string>
#include <vector>

#include "model/mot/layers.h"

namespace stwam {
namespace {

// The reference: the plain per-head softmax(q k^T / sqrt(hd)) v, written out here.
torch::Tensor ReferenceAttention(const torch::Tensor& q, const torch::Tensor& k, const torch::Tensor& v, int64_t heads,
                                 const torch::Tensor& mask4) {
  const auto b = q.size(0), sq = q.size(1), sk = k.size(1), hd = q.size(2) / heads;
  auto qh = q.view({b, sq, heads, hd}).permute({0, 2, 1, 3});
  auto kh = k.view({b, sk, heads, hd}).permute({0, 2, 1, 3});
  auto vh = v.view({b, sk, heads, hd}).permute({0, 2, 1, 3});
  auto scores = torch::matmul(qh, kh.transpose(-2, -1)) / std::sqrt(static_cast<double>(hd));
  if (mask4.defined()) scores = scores.masked_fill(mask4.logical_not(), -1e30);
  return torch::matmul(torch::softmax(scores, -1), vh).permute({0, 2, 1, 3}).reshape({b, sq, heads * hd});
}

struct MaskCase {
  std::string name;
  torch::Tensor mask;   // As MultiHeadAttention takes it.
  torch::Tensor mask4;  // The same, broadcastable to [B, heads, Sq, Sk].
};

std::vector<MaskCase> MaskCases(int64_t b, int64_t heads, int64_t sq, int64_t sk) {
  torch::manual_seed(3);
  // Every row keeps at least its first key, so no row is fully masked.
  auto keep_first = [&](torch::Tensor m) {
    m.select(-1, 0).fill_(true);
    return m;
  };
  auto m2 = keep_first(torch::rand({sq, sk}) > 0.4);
  auto m3 = keep_first(torch::rand({b, sq, sk}) > 0.4);
  auto cross = keep_first(torch::rand({b, 1, sk}) > 0.3);  // What cross-attention passes: [B, 1, L].
  auto m4 = keep_first(torch::rand({b, heads, sq, sk}) > 0.4);
  return {{"none", {}, {}},
          {"[Sq,Sk]", m2, m2.view({1, 1, sq, sk})},
          {"[B,Sq,Sk]", m3, m3.unsqueeze(1)},
          {"[B,1,Sk]", cross, cross.unsqueeze(1)},
          {"[B,H,Sq,Sk]", m4, m4}};
}

// The head-parallel path (no autograd, float32 CPU) and the autograd path must both equal the
// written-out reference, for every mask shape, at batch 1 and 4, with q, k, v as the experts pass them
// (k and v longer than q, q a column slice of a wider tensor).
TEST(MultiHeadAttention, EveryPathEqualsTheReference) {
  const int64_t heads = 4, hd = 32, sq = 32, sk = 122;
  for (int64_t b : {1, 4}) {
    torch::manual_seed(b);
    auto wide = torch::randn({b, sq, 2 * heads * hd});
    auto q = wide.narrow(2, heads * hd, heads * hd);  // Strided rows, as after a fused projection.
    auto k = torch::randn({b, sk, heads * hd});
    auto v = torch::randn({b, sk, heads * hd});
    for (const auto& c : MaskCases(b, heads, sq, sk)) {
      const auto expected = ReferenceAttention(q, k, v, heads, c.mask4);
      torch::Tensor no_grad, inference, with_grad;
      {
        torch::NoGradGuard guard;
        no_grad = MultiHeadAttention(q, k, v, heads, c.mask);
      }
      {
        c10::InferenceMode guard;
        inference = MultiHeadAttention(q, k, v, heads, c.mask).clone();
      }
      with_grad = MultiHeadAttention(q.detach().requires_grad_(true), k, v, heads, c.mask);
      const std::string what = "b=" + std::to_string(b) + " mask " + c.name;
      ASSERT_EQ(no_grad.sizes(), expected.sizes()) << what;
      EXPECT_LT((no_grad - expected).abs().max().item<double>(), 2e-5) << what;
      EXPECT_LT((inference - expected).abs().max().item<double>(), 2e-5) << what;
      EXPECT_LT((with_grad.detach() - expected).abs().max().item<double>(), 2e-5) << what;
      EXPECT_TRUE(with_grad.requires_grad()) << what;
    }
  }
}

// Masked keys get no weight: changing their values changes nothing, while changing a kept key's does.
TEST(MultiHeadAttention, MaskedKeysDoNotContribute) {
  torch::NoGradGuard guard;
  const int64_t b = 2, heads = 2, hd = 8, sq = 5, sk = 7;
  auto q = torch::randn({b, sq, heads * hd}), k = torch::randn({b, sk, heads * hd}),
       v = torch::randn({b, sk, heads * hd});
  auto mask = torch::ones({b, 1, sk}, torch::kBool);
  mask.select(2, 6).fill_(false);
  const auto out = MultiHeadAttention(q, k, v, heads, mask);
  auto v2 = v.clone();
  v2.select(1, 6).add_(100.0);
  EXPECT_LT((MultiHeadAttention(q, k, v2, heads, mask) - out).abs().max().item<double>(), 1e-6);
  v2.select(1, 0).add_(100.0);
  EXPECT_GT((MultiHeadAttention(q, k, v2, heads, mask) - out).abs().max().item<double>(), 1e-2);
}

// The result does not depend on how many intra-op threads share the heads.
TEST(MultiHeadAttention, SameResultOnOneAndTwoThreads) {
  torch::NoGradGuard guard;
  const int threads = at::get_num_threads();
  auto q = torch::randn({3, 16, 64}), k = torch::randn({3, 40, 64}), v = torch::randn({3, 40, 64});
  at::set_num_threads(1);
  const auto one = MultiHeadAttention(q, k, v, 4);
  at::set_num_threads(2);
  const auto two = MultiHeadAttention(q, k, v, 4);
  at::set_num_threads(threads);
  EXPECT_TRUE(torch::equal(one, two));
}

// The experts' FFN computes the tanh GELU; without autograd it takes a faster formula, which must
// agree with LibTorch's kernel (the autograd path) to float32 rounding.
TEST(Mlp, TanhGeluWithoutAutogradEqualsTheKernel) {
  torch::manual_seed(5);
  Mlp mlp(16, 64, 16, Activation::kGeluTanh);
  auto x = torch::randn({3, 9, 16}) * 4;
  const auto with_grad = mlp->forward(x);
  torch::Tensor fast;
  {
    torch::NoGradGuard guard;
    fast = mlp->forward(x);
  }
  auto h = torch::nn::functional::linear(x, mlp->named_parameters()["0.weight"], mlp->named_parameters()["0.bias"]);
  const auto expected = torch::nn::functional::linear(torch::gelu(h, "tanh"), mlp->named_parameters()["2.weight"],
                                                      mlp->named_parameters()["2.bias"]);
  EXPECT_LT((with_grad.detach() - expected).abs().max().item<double>(), 1e-6);
  EXPECT_LT((fast - expected).abs().max().item<double>(), 1e-5);
  EXPECT_GT(fast.abs().max().item<double>(), 0.1);
}

}  // namespace
}  // namespace stwam
