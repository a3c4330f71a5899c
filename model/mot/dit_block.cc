#include "model/mot/dit_block.h"

namespace stwam {

DiTBlockImpl::DiTBlockImpl(int64_t hidden_dim, int64_t ffn_dim, int64_t num_heads, int64_t head_dim, double eps)
    : num_heads_(num_heads), eps_(eps) {
  self_attn_ = register_module("self_attn", AttentionProjections(hidden_dim, num_heads, head_dim, eps));
  cross_attn_ = register_module("cross_attn", AttentionProjections(hidden_dim, num_heads, head_dim, eps));
  norm3_ = register_module("norm3", torch::nn::LayerNorm(torch::nn::LayerNormOptions({hidden_dim}).eps(eps)));
  ffn_ = register_module("ffn", Mlp(hidden_dim, ffn_dim, hidden_dim, Activation::kGeluTanh));
  modulation_ = register_parameter("modulation", torch::randn({1, 6, hidden_dim}) / std::sqrt(double(hidden_dim)));
}

LayerModulation DiTBlockImpl::SplitModulation(const torch::Tensor& t_mod) const {
  const bool per_token = t_mod.dim() == 4;
  auto base = modulation_.to(t_mod.scalar_type());
  auto m = base + t_mod;  // [B, 6, D] or [B, S, 6, D] (base broadcasts over B and S).
  auto chunks = m.chunk(6, per_token ? 2 : 1);
  for (auto& c : chunks) c = per_token ? c.squeeze(2) : c;  // [B, S, D] or [B, 1, D].
  return {chunks[0], chunks[1] + 1, chunks[2], chunks[3], chunks[4] + 1, chunks[5]};
}

AttentionInputs DiTBlockImpl::BeginLayer(const torch::Tensor& x, const LayerModulation& mod, const RopeTable& rope) {
  auto h = Modulate(PlainLayerNorm(x, eps_), mod.shift_msa, mod.gain_msa);
  auto& p = *self_attn_;
  torch::Tensor q, k, v;
  // Without autograd, on the CPU and for small projections, one GEMM computes q|k|v: its weight is
  // concatenated per call, a copy of at most 1 MiB that stays in cache and can never go stale after a
  // reload. At the paper's widths (tens of MiB per layer) or on a GPU the copy would cost more than it
  // saves.
  constexpr int64_t kMaxFusedBytes = int64_t{1} << 20;
  const bool fuse = !torch::GradMode::is_enabled() && h.device().is_cpu() &&
                    3 * p.q->weight.numel() * p.q->weight.element_size() <= kMaxFusedBytes;
  if (!fuse) {
    q = Project(p.q, h), k = Project(p.k, h), v = Project(p.v, h);
  } else {
    auto qkv = torch::linear(h, torch::cat({p.q->weight, p.k->weight, p.v->weight}),
                             torch::cat({p.q->bias, p.k->bias, p.v->bias}))
                   .chunk(3, -1);
    q = qkv[0], k = qkv[1], v = qkv[2];
  }
  q = p.norm_q->forward(q);
  k = p.norm_k->forward(k);
  return {ApplyRope(q, rope, num_heads_), ApplyRope(k, rope, num_heads_), v};
}

CrossAttentionContext DiTBlockImpl::ProjectContext(const torch::Tensor& context, const torch::Tensor& mask) {
  return {cross_attn_->norm_k->forward(Project(cross_attn_->k, context)), Project(cross_attn_->v, context), mask};
}

torch::Tensor DiTBlockImpl::FinishLayer(const torch::Tensor& x, const torch::Tensor& attention,
                                        const LayerModulation& mod, const CrossAttentionContext& context) {
  auto out = torch::addcmul(x, mod.gate_msa, Project(self_attn_->o, attention));
  auto q = cross_attn_->norm_q->forward(Project(cross_attn_->q, norm3_->forward(out)));
  torch::Tensor mask;
  if (context.mask.defined()) mask = context.mask.unsqueeze(1);  // [B, 1, L]: same for every query.
  out = out + Project(cross_attn_->o, MultiHeadAttention(q, context.k, context.v, num_heads_, mask));
  auto h = Modulate(PlainLayerNorm(out, eps_), mod.shift_mlp, mod.gain_mlp);
  return torch::addcmul(out, mod.gate_mlp, ffn_->forward(h));
}

}  // namespace stwam
