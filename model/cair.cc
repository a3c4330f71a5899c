#include "model/cair.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <sstream>
#include <stdexcept>

namespace stwam {

namespace {

std::string Shape(const torch::Tensor& t) {
  std::ostringstream out;
  out << t.sizes();
  return out.str();
}

void Require(bool ok, const std::string& message) {
  if (!ok) throw std::invalid_argument(message);
}

// For per-call checks: the message is only built on failure.
template <typename MessageFn>
void RequireLazy(bool ok, MessageFn&& message) {
  if (!ok) throw std::invalid_argument(message());
}

std::string ShapeOrUndefined(const torch::Tensor& t) { return t.defined() ? Shape(t) : std::string("undefined"); }

void ValidateSizes(const CairConfig& config, int dino_dim, int text_dim, int history_frames) {
  auto positive = [](const char* name, int value) {
    Require(value > 0, std::string("CAIR: ") + name + " must be positive, got " + std::to_string(value));
  };
  positive("cair.vlm_dim", config.vlm_dim);
  positive("cair.resampler_dim", config.resampler_dim);
  positive("cair.num_heads", config.num_heads);
  positive("cair.num_output_tokens", config.num_output_tokens);
  positive("dino_dim", dino_dim);
  positive("text_dim", text_dim);
  positive("history_frames", history_frames);
  Require(config.num_layers >= 0, "CAIR: cair.num_layers must be >= 0, got " + std::to_string(config.num_layers));
  Require(config.eps > 0, "CAIR: cair.eps must be positive, got " + std::to_string(config.eps));
  Require(config.resampler_dim % config.num_heads == 0,
          "CAIR: cair.resampler_dim (" + std::to_string(config.resampler_dim) +
              ") must be divisible by cair.num_heads (" + std::to_string(config.num_heads) + ")");
}

// LayerNorm with statistics and affine in float32, result in the input dtype: what PyTorch's CUDA
// kernels do for bf16/fp16, and it also works on CPUs that lack half-precision layer_norm.
torch::Tensor LayerNorm32(const torch::nn::LayerNorm& norm, const torch::Tensor& x, double eps) {
  const auto& shape = norm->options.normalized_shape();
  return torch::layer_norm(x.to(torch::kFloat), shape, norm->weight.to(torch::kFloat), norm->bias.to(torch::kFloat),
                           eps)
      .to(x.scalar_type());
}

}  // namespace

// ---------------------------------------------------------------------------------------------
// CairAttention

CairAttentionImpl::CairAttentionImpl(int embed_dim, int num_heads) : embed_dim_(embed_dim), num_heads_(num_heads) {
  Require(embed_dim > 0 && num_heads > 0 && embed_dim % num_heads == 0,
          "CairAttention: embed_dim " + std::to_string(embed_dim) + " must be a positive multiple of num_heads " +
              std::to_string(num_heads));
  // Same initialisation as nn.MultiheadAttention (the values are normally overwritten by a checkpoint).
  in_proj_weight = register_parameter("in_proj_weight", torch::empty({3 * embed_dim_, embed_dim_}));
  torch::nn::init::xavier_uniform_(in_proj_weight);
  in_proj_bias = register_parameter("in_proj_bias", torch::zeros({3 * embed_dim_}));
  out_proj = register_module("out_proj", torch::nn::Linear(embed_dim_, embed_dim_));
  torch::NoGradGuard no_grad;
  out_proj->bias.zero_();
}

torch::Tensor CairAttentionImpl::Forward(const torch::Tensor& query, const torch::Tensor& key_value,
                                         const torch::Tensor& key_padding_mask) {
  const int64_t e = embed_dim_, heads = num_heads_, head_dim = e / heads;
  RequireLazy(key_value.dim() == 3 && key_value.size(2) == e, [&] {
    return std::string("CairAttention: key_value must be [B,Lk," + std::to_string(e) + "], got " + Shape(key_value));
  });
  RequireLazy((query.dim() == 3 && query.size(0) == key_value.size(0) && query.size(2) == e) ||
                  (query.dim() == 2 && query.size(1) == e),
              [&] {
                return std::string("CairAttention: query must be [B,Lq," + std::to_string(e) + "] or [Lq," +
                                   std::to_string(e) + "], got " + Shape(query));
              });
  const int64_t batch = key_value.size(0), lk = key_value.size(1), lq = query.size(-2);

  // Packed projection: rows [0,E) are q, [E,2E) k, [2E,3E) v. Keys and values come from the same
  // tensor here, so their projections share one GEMM.
  auto q = torch::linear(query, in_proj_weight.narrow(0, 0, e), in_proj_bias.narrow(0, 0, e));
  auto kv = torch::linear(key_value, in_proj_weight.narrow(0, e, 2 * e), in_proj_bias.narrow(0, e, 2 * e));
  if (q.dim() == 2) q = q.unsqueeze(0).expand({batch, lq, e});  // Shared queries: projected once.

  // The attention core runs in float32 whatever the weights' dtype, like the fused SDPA kernels the
  // official code uses on GPU (fp32 accumulation and softmax). The query side is tiny (8 tokens),
  // so the explicit scores tensor costs nothing and one code path serves LibTorch 1.13 and 2.x.
  const auto out_dtype = q.scalar_type();
  auto q4 = q.to(torch::kFloat).reshape({batch, lq, heads, head_dim}).transpose(1, 2);
  auto k4 = kv.narrow(-1, 0, e).to(torch::kFloat).reshape({batch, lk, heads, head_dim}).transpose(1, 2);
  auto v4 = kv.narrow(-1, e, e).to(torch::kFloat).reshape({batch, lk, heads, head_dim}).transpose(1, 2);
  auto scores = torch::matmul(q4 * (1.0 / std::sqrt(static_cast<double>(head_dim))), k4.transpose(-2, -1));
  if (key_padding_mask.defined()) {
    RequireLazy(key_padding_mask.dim() == 2 && key_padding_mask.size(0) == batch && key_padding_mask.size(1) == lk,
                [&] {
                  return std::string("CairAttention: key_padding_mask must be [" + std::to_string(batch) + "," +
                                     std::to_string(lk) + "], got " + Shape(key_padding_mask));
                });
    auto ignore = key_padding_mask.to(scores.device(), torch::kBool).view({batch, 1, 1, lk});
    scores = scores.masked_fill(ignore, -std::numeric_limits<float>::infinity());
  }
  auto out = torch::matmul(torch::softmax(scores, -1), v4);  // [B,H,Lq,Dh]
  out = out.transpose(1, 2).reshape({batch, lq, e}).to(out_dtype);
  return out_proj(out);
}

// ---------------------------------------------------------------------------------------------
// CairFusionLayer

CairFusionLayerImpl::CairFusionLayerImpl(int embed_dim, int num_heads, double eps) : eps_(eps) {
  auto norm_options = torch::nn::LayerNormOptions({embed_dim}).eps(eps);
  q_norm = register_module("q_norm", torch::nn::LayerNorm(norm_options));
  h_norm = register_module("h_norm", torch::nn::LayerNorm(norm_options));
  attn = register_module("attn", CairAttention(embed_dim, num_heads));
  ffn_norm_ = torch::nn::LayerNorm(norm_options);
  ffn_fc1_ = torch::nn::Linear(embed_dim, 4 * embed_dim);
  ffn_fc2_ = torch::nn::Linear(4 * embed_dim, embed_dim);
  // The Sequential only provides the official names ffn.{0,1,2,3}; Forward uses the shared holders.
  ffn = register_module("ffn", torch::nn::Sequential(ffn_norm_, ffn_fc1_, torch::nn::SiLU(), ffn_fc2_));
}

torch::Tensor CairFusionLayerImpl::Forward(const torch::Tensor& x, const torch::Tensor& history) {
  auto y = x + attn->Forward(LayerNorm32(q_norm, x, eps_), LayerNorm32(h_norm, history, eps_));
  return y + ffn_fc2_(torch::silu(ffn_fc1_(LayerNorm32(ffn_norm_, y, eps_))));
}

// ---------------------------------------------------------------------------------------------
// CairAdapter

CairAdapterImpl::CairAdapterImpl(const CairConfig& config, int dino_dim, int text_dim, int history_frames)
    : config_(config), dino_dim_(dino_dim), text_dim_(text_dim), history_frames_(history_frames) {
  ValidateSizes(config, dino_dim, text_dim, history_frames);
  const int e = config.resampler_dim;
  qwen_queries = register_parameter("qwen_queries", torch::randn({config.num_output_tokens, e}) * 0.02);
  qwen_in = register_module("qwen_in", torch::nn::Linear(config.vlm_dim, e));
  qwen_attn = register_module("qwen_attn", CairAttention(e, config.num_heads));
  history_in = register_module("history_in", torch::nn::Linear(dino_dim, e));
  history_time_embed = register_module("history_time_embed", torch::nn::Embedding(history_frames, e));
  fusion_layers = register_module("fusion_layers", torch::nn::ModuleList());
  for (int i = 0; i < config.num_layers; ++i) {
    layers_.emplace_back(e, config.num_heads, config.eps);
    fusion_layers->push_back(layers_.back());
  }
  out_norm = register_module("out_norm", torch::nn::LayerNorm(torch::nn::LayerNormOptions({e}).eps(config.eps)));
  out = register_module("out", torch::nn::Linear(e, text_dim));
}

torch::Tensor CairAdapterImpl::Forward(const torch::Tensor& vlm_hidden, const torch::Tensor& vlm_mask,
                                       const torch::Tensor& history_dino, CairIntermediates* intermediates) {
  RequireLazy(vlm_hidden.defined() && vlm_hidden.dim() == 3 && vlm_hidden.size(1) > 0 &&
                  vlm_hidden.size(2) == config_.vlm_dim && vlm_hidden.is_floating_point(),
              [&] {
                return std::string("CAIR: vlm_hidden must be floating point [B,Lq>0," +
                                   std::to_string(config_.vlm_dim) + "], got " + ShapeOrUndefined(vlm_hidden));
              });
  const int64_t batch = vlm_hidden.size(0), lq = vlm_hidden.size(1);
  RequireLazy(vlm_mask.defined() && vlm_mask.dim() == 2 && vlm_mask.size(0) == batch && vlm_mask.size(1) == lq, [&] {
    return std::string("CAIR: vlm_mask must be [" + std::to_string(batch) + "," + std::to_string(lq) + "], got " +
                       ShapeOrUndefined(vlm_mask));
  });
  RequireLazy(
      vlm_mask.scalar_type() == torch::kBool || c10::isIntegralType(vlm_mask.scalar_type(), /*includeBool=*/false),
      [&] { return std::string("CAIR: vlm_mask must be bool or integer (true/1 = real token)"); });
  RequireLazy(
      history_dino.defined() && history_dino.dim() == 5 && history_dino.size(0) == batch &&
          history_dino.size(1) == dino_dim_ && history_dino.size(2) >= 1 && history_dino.size(2) <= history_frames_ &&
          history_dino.numel() > 0 && history_dino.is_floating_point(),
      [&] {
        return std::string("CAIR: history_dino must be floating point [" + std::to_string(batch) + "," +
                           std::to_string(dino_dim_) + ",T,h>0,w>0] with 1 <= T <= " + std::to_string(history_frames_) +
                           ", got " + ShapeOrUndefined(history_dino));
      });

  const auto dtype = qwen_in->weight.scalar_type();
  const auto device = qwen_in->weight.device();
  auto real = vlm_mask.scalar_type() == torch::kBool ? vlm_mask : vlm_mask.ne(0);
  if (real.device().is_cpu()) {
    // Cheap here (no device sync); on an accelerator the check is skipped and such a sample yields NaN.
    RequireLazy(real.any(1).all().item<bool>(),
                [&] { return std::string("CAIR: every sample needs at least one real token in vlm_mask"); });
  }
  real = real.to(device);

  // Resampler. Padded slots are zeroed first so that whatever they hold (even NaN/Inf) cannot leak
  // through the zero attention weights; the keys themselves are excluded by the padding mask.
  auto hidden = vlm_hidden.to(device, dtype).masked_fill(real.logical_not().unsqueeze(-1), 0);
  auto resampled = qwen_attn->Forward(qwen_queries.to(dtype), qwen_in(hidden), real.logical_not());

  // History tokens in (t, h, w) order, each frame plus its slot's learned time embedding.
  const int64_t frames = history_dino.size(2), grid = history_dino.size(3) * history_dino.size(4);
  const int64_t e = config_.resampler_dim;
  auto history = history_dino.to(device, dtype).permute({0, 2, 3, 4, 1}).reshape({batch, frames * grid, dino_dim_});
  history = history_in(history).view({batch, frames, grid, e}) +
            history_time_embed->weight.narrow(0, 0, frames).view({1, frames, 1, e});
  history = history.view({batch, frames * grid, e});

  auto x = resampled;
  for (auto& layer : layers_) x = layer->Forward(x, history);
  auto result = out(LayerNorm32(out_norm, x, config_.eps));

  if (intermediates != nullptr) {
    intermediates->qwen_resampled_tokens = resampled;
    intermediates->history_tokens = history;
  }
  return result;
}

void LoadCairWeights(CairAdapterImpl& adapter, const TensorMap& tensors, const std::string& what) {
  LoadStrict(adapter, tensors, what);
}

int64_t CairParameterCount(const CairConfig& config, int dino_dim, int text_dim, int history_frames) {
  ValidateSizes(config, dino_dim, text_dim, history_frames);
  const int64_t e = config.resampler_dim;
  auto linear = [](int64_t in, int64_t out) { return in * out + out; };
  const int64_t attention = linear(e, 3 * e) + linear(e, e);
  const int64_t layer_norm = 2 * e;
  const int64_t fusion_layer = 3 * layer_norm + attention + linear(e, 4 * e) + linear(4 * e, e);
  return static_cast<int64_t>(config.num_output_tokens) * e                // qwen_queries
         + linear(config.vlm_dim, e) + attention                           // qwen_in, qwen_attn
         + linear(dino_dim, e) + static_cast<int64_t>(history_frames) * e  // history_in, history_time_embed
         + config.num_layers * fusion_layer                                // fusion_layers
         + layer_norm + linear(e, text_dim);                               // out_norm, out
}

std::vector<int64_t> HistoryIndices(int64_t latest_index, const std::vector<int>& offsets, int64_t first_index) {
  Require(first_index <= latest_index, "HistoryIndices: first_index " + std::to_string(first_index) +
                                           " is after latest_index " + std::to_string(latest_index));
  std::vector<int64_t> indices;
  indices.reserve(offsets.size());
  for (int offset : offsets) indices.push_back(std::clamp(latest_index + offset, first_index, latest_index));
  return indices;
}

}  // namespace stwam
