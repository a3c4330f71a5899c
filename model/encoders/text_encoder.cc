#include "model/encoders/text_encoder.h"

#include <cmath>
#include <limits>
#include <stdexcept>

namespace stwam {

// T5's RMS norm: no mean subtraction, no bias. Statistics in float32; the result is cast back to
// the weight dtype only for half types, exactly as the official module.
class T5LayerNormImpl : public torch::nn::Module {
 public:
  T5LayerNormImpl(int64_t dim, double eps) : eps_(eps) { weight_ = register_parameter("weight", torch::ones({dim})); }

  torch::Tensor forward(const torch::Tensor& x) {
    auto y = x * torch::rsqrt(x.to(torch::kFloat).pow(2).mean(-1, /*keepdim=*/true) + eps_);
    if (weight_.scalar_type() == torch::kHalf || weight_.scalar_type() == torch::kBFloat16) {
      y = y.to(weight_.scalar_type());
    }
    return weight_ * y;
  }

 private:
  double eps_;
  torch::Tensor weight_;
};

namespace {

constexpr double kPi = 3.14159265358979323846;

// torch.finfo(dtype).min.
double LowestValue(torch::ScalarType dtype) {
  switch (dtype) {
    case torch::kHalf:
      return static_cast<double>(std::numeric_limits<c10::Half>::lowest());
    case torch::kBFloat16:
      return static_cast<double>(std::numeric_limits<c10::BFloat16>::lowest());
    case torch::kDouble:
      return std::numeric_limits<double>::lowest();
    default:
      return std::numeric_limits<float>::lowest();
  }
}

// The tanh approximation of GELU, written out as upstream does (not torch's fused kernel) so
// that float results agree bit for bit.
torch::Tensor GeluTanh(const torch::Tensor& x) {
  return 0.5 * x * (1.0 + torch::tanh(std::sqrt(2.0 / kPi) * (x + 0.044715 * torch::pow(x, 3.0))));
}

// Upstream clamps a float16 residual stream only when it overflowed; torch::where keeps that
// decision on the device instead of syncing on `isinf(x).any()`.
torch::Tensor Fp16Clamp(const torch::Tensor& x) {
  if (x.scalar_type() != torch::kHalf) return x;
  const double limit = 65504.0 - 1000.0;
  return torch::where(torch::isinf(x).any(), x.clamp(-limit, limit), x);
}

class T5RelativeEmbeddingImpl : public torch::nn::Module {
 public:
  T5RelativeEmbeddingImpl(int num_buckets, int num_heads, int max_distance)
      : num_buckets_(num_buckets), max_distance_(max_distance) {
    embedding_ = register_module("embedding", torch::nn::Embedding(num_buckets, num_heads));
  }

  // [1, heads, L, L] bias for the given bucket table [L, L].
  torch::Tensor FromBuckets(const torch::Tensor& buckets) {
    return embedding_(buckets).permute({2, 0, 1}).unsqueeze(0);
  }

  torch::Tensor forward(int64_t length) {
    const auto device = embedding_->weight.device();
    return FromBuckets(T5RelativePositionBuckets(length, length, num_buckets_, max_distance_, true, device));
  }

 private:
  int num_buckets_;
  int max_distance_;
  torch::nn::Embedding embedding_{nullptr};
};
TORCH_MODULE(T5RelativeEmbedding);

class T5AttentionImpl : public torch::nn::Module {
 public:
  T5AttentionImpl(int64_t dim, int64_t dim_attn, int64_t num_heads)
      : num_heads_(num_heads), head_dim_(dim_attn / num_heads) {
    auto linear = [](int64_t in, int64_t out) {
      return torch::nn::Linear(torch::nn::LinearOptions(in, out).bias(false));
    };
    q_ = register_module("q", linear(dim, dim_attn));
    k_ = register_module("k", linear(dim, dim_attn));
    v_ = register_module("v", linear(dim, dim_attn));
    o_ = register_module("o", linear(dim_attn, dim));
  }

  // x [B,L,dim]; key_valid [B,1,1,L] bool or undefined; pos_bias [1,H,L,L].
  torch::Tensor forward(const torch::Tensor& x, const torch::Tensor& key_valid, const torch::Tensor& pos_bias) {
    const int64_t b = x.size(0), l = x.size(1);
    auto q = q_(x).view({b, l, num_heads_, head_dim_}).transpose(1, 2);
    auto k = k_(x).view({b, l, num_heads_, head_dim_}).transpose(1, 2);
    auto v = v_(x).view({b, l, num_heads_, head_dim_}).transpose(1, 2);
    // Masked keys get finfo.min in place of their position bias (upstream's masked_fill), and
    // there is deliberately no 1/sqrt(d) scaling: T5 folds it into the weights.
    auto bias = pos_bias.to(x.scalar_type()).expand({b, num_heads_, l, l});
    if (key_valid.defined()) {
      const double lowest = LowestValue(x.scalar_type());
      bias = bias.masked_fill(key_valid.logical_not(), lowest);
    }
    auto scores = torch::matmul(q, k.transpose(-1, -2)) + bias;
    auto attn = torch::softmax(scores.to(torch::kFloat), -1).to(x.scalar_type());
    auto out = torch::matmul(attn, v).transpose(1, 2).reshape({b, l, num_heads_ * head_dim_});
    return o_(out);
  }

 private:
  int64_t num_heads_, head_dim_;
  torch::nn::Linear q_{nullptr}, k_{nullptr}, v_{nullptr}, o_{nullptr};
};
TORCH_MODULE(T5Attention);

class T5FeedForwardImpl : public torch::nn::Module {
 public:
  T5FeedForwardImpl(int64_t dim, int64_t dim_ffn) {
    auto linear = [](int64_t in, int64_t out) {
      return torch::nn::Linear(torch::nn::LinearOptions(in, out).bias(false));
    };
    // Upstream's gate is Sequential(Linear, GELU); only the Linear has weights ("gate.0").
    gate_ = register_module("gate", torch::nn::Sequential(linear(dim, dim_ffn)));
    fc1_ = register_module("fc1", linear(dim, dim_ffn));
    fc2_ = register_module("fc2", linear(dim_ffn, dim));
  }

  torch::Tensor forward(const torch::Tensor& x) { return fc2_(fc1_(x) * GeluTanh(gate_->forward(x))); }

 private:
  torch::nn::Sequential gate_{nullptr};
  torch::nn::Linear fc1_{nullptr}, fc2_{nullptr};
};
TORCH_MODULE(T5FeedForward);

class T5BlockImpl : public torch::nn::Module {
 public:
  explicit T5BlockImpl(const TextEncoderConfig& c) {
    norm1_ = register_module("norm1", std::make_shared<T5LayerNormImpl>(c.dim, c.eps));
    attn_ = register_module("attn", T5Attention(c.dim, c.dim_attn, c.num_heads));
    norm2_ = register_module("norm2", std::make_shared<T5LayerNormImpl>(c.dim, c.eps));
    ffn_ = register_module("ffn", T5FeedForward(c.dim, c.ffn_dim));
    pos_embedding_ = register_module("pos_embedding", T5RelativeEmbedding(c.num_buckets, c.num_heads, c.max_distance));
  }

  torch::Tensor forward(torch::Tensor x, const torch::Tensor& key_valid, const torch::Tensor& buckets) {
    const auto pos_bias = pos_embedding_->FromBuckets(buckets);
    x = Fp16Clamp(x + attn_(norm1_->forward(x), key_valid, pos_bias));
    x = Fp16Clamp(x + ffn_(norm2_->forward(x)));
    return x;
  }

  T5RelativeEmbedding& pos_embedding() { return pos_embedding_; }

 private:
  std::shared_ptr<T5LayerNormImpl> norm1_, norm2_;
  T5Attention attn_{nullptr};
  T5FeedForward ffn_{nullptr};
  T5RelativeEmbedding pos_embedding_{nullptr};
};
TORCH_MODULE(T5Block);

void CheckPositive(int value, const char* field) {
  if (value <= 0) {
    throw std::invalid_argument(std::string("TextEncoderConfig.") + field + " must be positive, got " +
                                std::to_string(value));
  }
}

}  // namespace

torch::Tensor T5RelativePositionBuckets(int64_t query_length, int64_t key_length, int num_buckets, int max_distance,
                                        bool bidirectional, torch::Device device) {
  auto opts = torch::TensorOptions().dtype(torch::kLong).device(device);
  auto rel = torch::arange(key_length, opts).unsqueeze(0) - torch::arange(query_length, opts).unsqueeze(1);
  int64_t buckets = num_buckets;
  torch::Tensor result;
  if (bidirectional) {
    buckets = num_buckets / 2;
    result = rel.gt(0).to(torch::kLong) * buckets;
    rel = rel.abs();
  } else {
    result = torch::zeros_like(rel);
    rel = -torch::min(rel, torch::zeros_like(rel));
  }
  const int64_t max_exact = buckets / 2;
  // Float32 throughout, like upstream: log(rel / max_exact) / log(max_dist / max_exact) * span,
  // truncated toward zero. rel == 0 gives -inf here but is taken from the exact branch.
  auto large = max_exact + (torch::log(rel.to(torch::kFloat) / static_cast<double>(max_exact)) /
                            std::log(static_cast<double>(max_distance) / static_cast<double>(max_exact)) *
                            static_cast<double>(buckets - max_exact))
                               .to(torch::kLong);
  large = torch::min(large, torch::full_like(large, buckets - 1));
  return result + torch::where(rel < max_exact, rel, large);
}

TextEncoderImpl::TextEncoderImpl(const TextEncoderConfig& config) : config_(config) {
  CheckPositive(config.vocab_size, "vocab_size");
  CheckPositive(config.dim, "dim");
  CheckPositive(config.dim_attn, "dim_attn");
  CheckPositive(config.ffn_dim, "ffn_dim");
  CheckPositive(config.num_heads, "num_heads");
  CheckPositive(config.num_layers, "num_layers");
  CheckPositive(config.max_distance, "max_distance");
  if (config.num_buckets < 4) {
    throw std::invalid_argument("TextEncoderConfig.num_buckets must be >= 4, got " +
                                std::to_string(config.num_buckets));
  }
  if (config.dim_attn % config.num_heads != 0) {
    throw std::invalid_argument("TextEncoderConfig.dim_attn (" + std::to_string(config.dim_attn) +
                                ") must be divisible by num_heads (" + std::to_string(config.num_heads) + ")");
  }
  token_embedding_ = register_module("token_embedding", torch::nn::Embedding(config.vocab_size, config.dim));
  blocks_ = register_module("blocks", torch::nn::ModuleList());
  for (int i = 0; i < config.num_layers; ++i) blocks_->push_back(T5Block(config));
  norm_ = register_module("norm", std::make_shared<T5LayerNormImpl>(config.dim, config.eps));
}

torch::Tensor TextEncoderImpl::Forward(const torch::Tensor& ids, const torch::Tensor& mask) {
  if (!ids.defined() || ids.dim() != 2) {
    throw std::invalid_argument("TextEncoder: ids must be [B, L], got " +
                                (ids.defined() ? c10::str(ids.sizes()) : std::string("undefined")));
  }
  if (ids.scalar_type() != torch::kLong && ids.scalar_type() != torch::kInt) {
    throw std::invalid_argument(std::string("TextEncoder: ids must be int64 or int32, got ") +
                                c10::toString(ids.scalar_type()));
  }
  if (mask.defined() && mask.sizes() != ids.sizes()) {
    throw std::invalid_argument("TextEncoder: mask " + c10::str(mask.sizes()) + " must match ids " +
                                c10::str(ids.sizes()));
  }
  const auto device = token_embedding_->weight.device();
  const int64_t b = ids.size(0), l = ids.size(1);
  torch::Tensor key_valid;
  if (mask.defined()) key_valid = mask.to(device).ne(0).view({b, 1, 1, l});
  // The bucket table is the same for every block; each block only owns its embedding of it.
  const auto buckets = T5RelativePositionBuckets(l, l, config_.num_buckets, config_.max_distance, true, device);
  auto x = token_embedding_(ids.to(device, torch::kLong));
  for (const auto& block : *blocks_) x = block->as<T5BlockImpl>()->forward(x, key_valid, buckets);
  return norm_->forward(x);
}

std::pair<torch::Tensor, torch::Tensor> TextEncoderImpl::EncodeContext(const torch::Tensor& ids,
                                                                       const torch::Tensor& mask) {
  if (!mask.defined()) throw std::invalid_argument("TextEncoder::EncodeContext: mask is required");
  auto out = Forward(ids, mask);
  const auto valid = mask.to(out.device()).ne(0);
  const auto lengths = valid.sum(1, /*keepdim=*/true);  // [B,1]
  // Upstream zeroes positions [len, L) (not the masked ones): the same thing for right padding.
  const auto keep = torch::arange(ids.size(1), lengths.options()).unsqueeze(0) < lengths;
  auto context = out.masked_fill(keep.logical_not().unsqueeze(-1), 0.0);
  return {context, torch::ones_like(valid)};
}

torch::Tensor TextEncoderImpl::PositionBias(int block, int64_t length) {
  if (block < 0 || block >= static_cast<int>(blocks_->size())) {
    throw std::out_of_range("TextEncoder::PositionBias: block " + std::to_string(block) + " outside [0, " +
                            std::to_string(blocks_->size()) + ")");
  }
  return (*blocks_)[block]->as<T5BlockImpl>()->pos_embedding()->forward(length);
}

void LoadTextEncoderWeights(TextEncoderImpl& module, const TensorMap& tensors, const std::string& what) {
  LoadStrict(module, tensors, what);
}

}  // namespace stwam
