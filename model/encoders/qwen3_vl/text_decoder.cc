#include "model/encoders/qwen3_vl/text_decoder.h"

#include <torch/version.h>

#include <cmath>
#include <limits>

namespace stwam {

namespace {

torch::Tensor RotateHalf(const torch::Tensor& x) {
  const int64_t half = x.size(-1) / 2;
  return torch::cat({-x.slice(-1, half), x.slice(-1, 0, half)}, -1);
}

class Qwen3VlTextLayerImpl : public torch::nn::Module {
 public:
  explicit Qwen3VlTextLayerImpl(const VlmConfig& c)
      : heads_(c.num_heads), kv_heads_(c.num_kv_heads), head_dim_(c.head_dim) {
    auto attn = register_module("self_attn", std::make_shared<torch::nn::Module>());
    q_proj = attn->register_module(
        "q_proj", torch::nn::Linear(torch::nn::LinearOptions(c.hidden_dim, heads_ * head_dim_).bias(false)));
    k_proj = attn->register_module(
        "k_proj", torch::nn::Linear(torch::nn::LinearOptions(c.hidden_dim, kv_heads_ * head_dim_).bias(false)));
    v_proj = attn->register_module(
        "v_proj", torch::nn::Linear(torch::nn::LinearOptions(c.hidden_dim, kv_heads_ * head_dim_).bias(false)));
    o_proj = attn->register_module(
        "o_proj", torch::nn::Linear(torch::nn::LinearOptions(heads_ * head_dim_, c.hidden_dim).bias(false)));
    q_norm = attn->register_module("q_norm", Qwen3RmsNorm(head_dim_, c.eps));
    k_norm = attn->register_module("k_norm", Qwen3RmsNorm(head_dim_, c.eps));
    auto mlp = register_module("mlp", std::make_shared<torch::nn::Module>());
    gate_proj = mlp->register_module("gate_proj",
                                     torch::nn::Linear(torch::nn::LinearOptions(c.hidden_dim, c.ffn_dim).bias(false)));
    up_proj = mlp->register_module("up_proj",
                                   torch::nn::Linear(torch::nn::LinearOptions(c.hidden_dim, c.ffn_dim).bias(false)));
    down_proj = mlp->register_module("down_proj",
                                     torch::nn::Linear(torch::nn::LinearOptions(c.ffn_dim, c.hidden_dim).bias(false)));
    input_layernorm = register_module("input_layernorm", Qwen3RmsNorm(c.hidden_dim, c.eps));
    post_attention_layernorm = register_module("post_attention_layernorm", Qwen3RmsNorm(c.hidden_dim, c.eps));
  }

  torch::Tensor forward(const torch::Tensor& x, const torch::Tensor& cos, const torch::Tensor& sin,
                        const torch::Tensor& mask) {
    const int64_t b = x.size(0), l = x.size(1);
    auto h = input_layernorm(x);
    auto q = q_norm(q_proj(h).view({b, l, heads_, head_dim_})).transpose(1, 2);
    auto k = k_norm(k_proj(h).view({b, l, kv_heads_, head_dim_})).transpose(1, 2);
    auto v = v_proj(h).view({b, l, kv_heads_, head_dim_}).transpose(1, 2);
    q = q * cos + RotateHalf(q) * sin;
    k = k * cos + RotateHalf(k) * sin;
    const int64_t rep = heads_ / kv_heads_;
    if (rep > 1) {  // Grouped-query attention: each KV head serves `rep` query heads.
      k = k.unsqueeze(2).expand({b, kv_heads_, rep, l, head_dim_}).reshape({b, heads_, l, head_dim_});
      v = v.unsqueeze(2).expand({b, kv_heads_, rep, l, head_dim_}).reshape({b, heads_, l, head_dim_});
    }
    auto a = Qwen3VlAttend(q, k, v, mask).transpose(1, 2).reshape({b, l, heads_ * head_dim_});
    auto y = x + o_proj(a);
    auto z = post_attention_layernorm(y);
    return y + down_proj(torch::silu(gate_proj(z)) * up_proj(z));
  }

  torch::nn::Linear q_proj{nullptr}, k_proj{nullptr}, v_proj{nullptr}, o_proj{nullptr};
  torch::nn::Linear gate_proj{nullptr}, up_proj{nullptr}, down_proj{nullptr};
  Qwen3RmsNorm q_norm{nullptr}, k_norm{nullptr}, input_layernorm{nullptr}, post_attention_layernorm{nullptr};

 private:
  int64_t heads_, kv_heads_, head_dim_;
};
TORCH_MODULE(Qwen3VlTextLayer);

#if TORCH_VERSION_MAJOR >= 2
// The dtype's finfo.min, which the reference adds at hidden keys.
double Lowest(const torch::Tensor& t) {
  switch (t.scalar_type()) {
    case torch::kFloat64:
      return std::numeric_limits<double>::lowest();
    case torch::kBFloat16:
      return static_cast<double>(std::numeric_limits<c10::BFloat16>::lowest());
    case torch::kHalf:
      return static_cast<double>(std::numeric_limits<c10::Half>::lowest());
    default:
      return std::numeric_limits<float>::lowest();
  }
}
#endif

}  // namespace

torch::Tensor Qwen3VlAttend(const torch::Tensor& q, const torch::Tensor& k, const torch::Tensor& v,
                            const torch::Tensor& mask) {
#if TORCH_VERSION_MAJOR >= 2
  c10::optional<at::Tensor> additive;
  if (mask.defined()) additive = torch::zeros(mask.sizes(), q.options()).masked_fill(mask.logical_not(), Lowest(q));
  return at::scaled_dot_product_attention(q, k, v, additive);
#else
  const double scale = 1.0 / std::sqrt(static_cast<double>(q.size(-1)));
  auto scores = torch::matmul(q, k.transpose(-2, -1)).to(torch::kFloat32) * scale;
  // lowest + score rounds to lowest in float32, so filling equals the reference's addition.
  if (mask.defined()) scores = scores.masked_fill(mask.logical_not(), std::numeric_limits<float>::lowest());
  return torch::matmul(torch::softmax(scores, -1).to(v.scalar_type()), v);
#endif
}

Qwen3RmsNormImpl::Qwen3RmsNormImpl(int64_t dim, double eps) : eps_(eps) {
  weight = register_parameter("weight", torch::ones({dim}));
}

torch::Tensor Qwen3RmsNormImpl::forward(const torch::Tensor& x) {
  auto f = x.to(torch::kFloat32);
  f = f * torch::rsqrt(f.pow(2).mean(-1, /*keepdim=*/true) + eps_);
  return weight * f.to(x.scalar_type());
}

torch::Tensor InterleavedMropeAngles(const torch::Tensor& position_ids, int64_t head_dim, double theta,
                                     const std::vector<int>& section) {
  const int64_t half = head_dim / 2;
  std::vector<int64_t> axis(static_cast<size_t>(half), 0);
  for (int64_t j = 0; j < half; ++j) {
    if (j % 3 == 1 && j < 3 * section[1]) axis[static_cast<size_t>(j)] = 1;
    if (j % 3 == 2 && j < 3 * section[2]) axis[static_cast<size_t>(j)] = 2;
  }
  auto opts = torch::TensorOptions().device(position_ids.device());
  auto inv_freq = 1.0 / torch::pow(theta, torch::arange(0, head_dim, 2, opts.dtype(torch::kInt64)).to(torch::kFloat32) /
                                              static_cast<double>(head_dim));
  auto sel = torch::tensor(axis, torch::kInt64).to(position_ids.device());
  // [3, B, L] -> [B, L, half]: pick each frequency's axis.
  auto pos = position_ids.to(torch::kFloat32).index_select(0, sel).permute({1, 2, 0});
  return pos * inv_freq;
}

Qwen3VlTextDecoderImpl::Qwen3VlTextDecoderImpl(const VlmConfig& config) : config_(config) {
  embed_tokens = register_module("embed_tokens", torch::nn::Embedding(config.vocab_size, config.hidden_dim));
  layers = register_module("layers", torch::nn::ModuleList());
  for (int i = 0; i < config.num_layers; ++i) layers->push_back(Qwen3VlTextLayer(config));
  norm = register_module("norm", Qwen3RmsNorm(config.hidden_dim, config.eps));
}

Qwen3VlTextOutput Qwen3VlTextDecoderImpl::forward(const torch::Tensor& embeds, const torch::Tensor& position_ids,
                                                  const torch::Tensor& mask,
                                                  const std::vector<torch::Tensor>& deepstack,
                                                  const torch::Tensor& image_mask, bool trace) {
  auto angles = InterleavedMropeAngles(position_ids.to(embeds.device()), config_.head_dim, config_.rope_theta,
                                       config_.mrope_section);
  auto emb = torch::cat({angles, angles}, -1).unsqueeze(1);  // [B, 1, L, head_dim]
  auto cos = emb.cos().to(embeds.scalar_type()), sin = emb.sin().to(embeds.scalar_type());
  auto m = mask.to(embeds.device());
  TORCH_CHECK(deepstack.empty() || image_mask.defined(), "Qwen3-VL text decoder: DeepStack features need image_mask");
  auto rows = deepstack.empty() ? torch::Tensor() : image_mask.to(embeds.device()).flatten().nonzero().squeeze(1);
  Qwen3VlTextOutput out;
  auto h = embeds;
  for (size_t i = 0; i < layers->size(); ++i) {
    h = layers[i]->as<Qwen3VlTextLayerImpl>()->forward(h, cos, sin, m);
    if (trace) out.layer_outputs.push_back(h);
    if (i < deepstack.size()) {
      TORCH_CHECK(deepstack[i].size(0) == rows.size(0), "Qwen3-VL text decoder: ", deepstack[i].size(0),
                  " DeepStack rows for ", rows.size(0), " image tokens");
      auto flat = h.reshape({-1, h.size(-1)}).index_add(0, rows, deepstack[i].to(h.scalar_type()));
      h = flat.view(h.sizes());
    }
  }
  out.prenorm = h;
  out.last_hidden_state = norm(h);
  return out;
}

}  // namespace stwam
