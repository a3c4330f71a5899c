#include "model/encoders/dino_encoder.h"

#include <torch/version.h>

#include <cmath>
#include <iostream>
#include <sstream>
#include <stdexcept>

#include "absl/strings/match.h"

namespace stwam {

namespace {

constexpr double kPi = 3.14159265358979323846;

void Require(bool ok, const std::string& message) {
  if (!ok) throw std::invalid_argument(message);
}

// Parameters of a frozen module: created without autograd so later in-place loads need no guard.
torch::Tensor FrozenZeros(c10::IntArrayRef sizes) { return torch::zeros(sizes).set_requires_grad(false); }

// Normalisation and matmuls run in the parameter dtype, except that reduced-precision inputs are
// normalised in float32 first (the official code normalises in the frame dtype, which is float32).
torch::ScalarType NormaliseDtype(torch::ScalarType param_dtype) {
  return param_dtype == torch::kFloat64 ? torch::kFloat64 : torch::kFloat32;
}

// Whether attention applies 1/sqrt(head_dim) itself (LibTorch 2.x's fused attention) rather than
// taking it folded into q.
constexpr bool kAttentionScales = TORCH_VERSION_MAJOR >= 2;

}  // namespace

// ---------------------------------------------------------------------------------------------
// One block: x += ls1 * Attn(norm1(x)); x += ls2 * MLP(norm2(x)).

class DinoBlockImpl : public torch::nn::Module {
 public:
  DinoBlockImpl(int64_t dim, int64_t num_heads, int64_t hidden, double eps)
      : dim_(dim), num_heads_(num_heads), head_dim_(dim / num_heads), eps_(eps) {
    norm1 = register_module("norm1", torch::nn::LayerNorm(torch::nn::LayerNormOptions({dim}).eps(eps)));
    attention = register_module("attention", std::make_shared<torch::nn::Module>());
    q_proj = attention->register_module("q_proj", torch::nn::Linear(torch::nn::LinearOptions(dim, dim)));
    k_proj = attention->register_module("k_proj", torch::nn::Linear(torch::nn::LinearOptions(dim, dim).bias(false)));
    v_proj = attention->register_module("v_proj", torch::nn::Linear(torch::nn::LinearOptions(dim, dim)));
    o_proj = attention->register_module("o_proj", torch::nn::Linear(torch::nn::LinearOptions(dim, dim)));
    auto ls1 = register_module("layer_scale1", std::make_shared<torch::nn::Module>());
    lambda1 = ls1->register_parameter("lambda1", FrozenZeros({dim}));
    norm2 = register_module("norm2", torch::nn::LayerNorm(torch::nn::LayerNormOptions({dim}).eps(eps)));
    mlp = register_module("mlp", std::make_shared<torch::nn::Module>());
    up_proj = mlp->register_module("up_proj", torch::nn::Linear(torch::nn::LinearOptions(dim, hidden)));
    down_proj = mlp->register_module("down_proj", torch::nn::Linear(torch::nn::LinearOptions(hidden, dim)));
    auto ls2 = register_module("layer_scale2", std::make_shared<torch::nn::Module>());
    lambda2 = ls2->register_parameter("lambda1", FrozenZeros({dim}));
  }

  // x [N, S, D]; rope tables [S, 2, 1, head_dim] (prefix rows are the identity rotation).
  torch::Tensor Forward(const torch::Tensor& x, const torch::Tensor& rope_cos, const torch::Tensor& rope_sin) const {
    const int64_t n = x.size(0), s = x.size(1);
    auto h = at::layer_norm(x, {dim_}, norm1->weight, norm1->bias, eps_);

    // One GEMM for q|k|v. The fused weight is rebuilt per call (a copy far cheaper than the GEMM) so
    // it can never go stale after a reload or a dtype/device change of the parameters.
    auto w_qkv = torch::cat({q_proj->weight, k_proj->weight, v_proj->weight}, 0);
    auto b_qkv = torch::cat({q_proj->bias, torch::zeros_like(q_proj->bias), v_proj->bias}, 0);
    auto qkv = at::linear(h, w_qkv, b_qkv).view({n, s, 3, num_heads_, head_dim_});

    // Rotate q and k together, writing them straight into head-major [2, N, H, S, hd] storage,
    // which attention wants anyway. rotate_half(x) * sin == swap_halves(x) * sin_signed.
    // A trainer fine-tuning the encoder needs autograd, which out= kernels lack:
    // then the same arithmetic runs out of place.
    const bool with_grad = qkv.requires_grad();
    auto qk = qkv.narrow(2, 0, 2);
    auto swapped = qk.unflatten(-1, {2, head_dim_ / 2}).flip(-2).flatten(-2);
    torch::Tensor qk_heads;
    if (with_grad) {
      qk_heads = (qk * rope_cos + swapped * rope_sin).permute({2, 0, 3, 1, 4});
    } else {
      qk_heads = torch::empty({2, n, num_heads_, s, head_dim_}, qkv.options());
      auto qk_out = qk_heads.permute({1, 3, 0, 2, 4});  // View as [N, S, 2, H, hd].
      at::mul_out(qk_out, qk, rope_cos);
      qk_out.addcmul_(swapped, rope_sin);
    }
    auto q = qk_heads[0], k = qk_heads[1];  // [N, H, S, hd], contiguous without grad.
    auto v = qkv.select(2, 2);              // [N, S, H, hd], strided.

    torch::Tensor attn;  // [N, S, H, hd]
#if TORCH_VERSION_MAJOR >= 2
    attn = at::scaled_dot_product_attention(q, k, v.transpose(1, 2)).transpose(1, 2);
#else
    auto scores = at::matmul(q, k.transpose(-2, -1));  // q carries the scale.
    auto probs = x.scalar_type() == torch::kFloat32 || x.scalar_type() == torch::kFloat64
                     ? at::softmax(scores, -1)
                     : at::softmax(scores, -1, torch::kFloat32).to(x.scalar_type());
    attn = at::matmul(probs, v.transpose(1, 2)).transpose(1, 2);
#endif
    attn = attn.reshape({n, s, dim_});
    auto y = torch::addcmul(x, at::linear(attn, o_proj->weight, o_proj->bias), lambda1);

    auto m = at::layer_norm(y, {dim_}, norm2->weight, norm2->bias, eps_);
    m = at::gelu(at::linear(m, up_proj->weight, up_proj->bias));
    m = at::linear(m, down_proj->weight, down_proj->bias);
    return torch::addcmul(y, m, lambda2);
  }

  torch::nn::LayerNorm norm1{nullptr}, norm2{nullptr};
  std::shared_ptr<torch::nn::Module> attention, mlp;
  torch::nn::Linear q_proj{nullptr}, k_proj{nullptr}, v_proj{nullptr}, o_proj{nullptr};
  torch::nn::Linear up_proj{nullptr}, down_proj{nullptr};
  torch::Tensor lambda1, lambda2;

 private:
  int64_t dim_, num_heads_, head_dim_;
  double eps_;
};

// ---------------------------------------------------------------------------------------------

std::pair<torch::Tensor, torch::Tensor> DinoRopeTables(int64_t grid_h, int64_t grid_w, int64_t head_dim, double theta) {
  Require(grid_h > 0 && grid_w > 0,
          "DinoRopeTables: grid must be positive, got " + std::to_string(grid_h) + "x" + std::to_string(grid_w));
  Require(head_dim > 0 && head_dim % 4 == 0,
          "DinoRopeTables: head_dim must be a positive multiple of 4, got " + std::to_string(head_dim));
  torch::NoGradGuard no_grad;
  const auto f32 = torch::TensorOptions().dtype(torch::kFloat32);
  // Patch centres (i + 0.5) / n per axis, mapped to [-1, 1]; float32 throughout like the official.
  auto coords_h = (torch::arange(grid_h, f32) + 0.5) / static_cast<double>(grid_h);
  auto coords_w = (torch::arange(grid_w, f32) + 0.5) / static_cast<double>(grid_w);
  auto grid = torch::meshgrid({coords_h, coords_w}, "ij");
  auto coords = torch::stack({grid[0], grid[1]}, -1).flatten(0, 1).mul(2.0).sub(1.0);  // [P, 2]
  // Exponents k * 4 / head_dim (computed in double, rounded once, as arange does), k < head_dim / 4.
  auto exponents = (torch::arange(head_dim / 4, torch::kFloat64) * (4.0 / static_cast<double>(head_dim))).to(f32);
  auto inv_freq = torch::pow(theta, exponents).reciprocal();                       // [hd/4]
  auto angles = (coords.unsqueeze(-1) * (2.0 * kPi)) * inv_freq.view({1, 1, -1});  // [P, 2, hd/4]
  angles = angles.flatten(1, 2).repeat({1, 2});                                    // [P, hd]
  return {torch::cos(angles), torch::sin(angles)};
}

DinoEncoderImpl::DinoEncoderImpl(const DinoConfig& config) : config_(config) {
  const auto& c = config_;
  Require(c.embed_dim > 0, "dino.embed_dim must be positive");
  Require(c.num_heads > 0 && c.embed_dim % c.num_heads == 0, "dino.embed_dim must be divisible by dino.num_heads");
  head_dim_ = c.embed_dim / c.num_heads;
  Require(head_dim_ % 4 == 0, "dino head_dim (embed_dim / num_heads) must be a multiple of 4");
  Require(c.num_layers > 0, "dino.num_layers must be positive");
  Require(c.patch_size > 0, "dino.patch_size must be positive");
  Require(c.num_register_tokens >= 0, "dino.num_register_tokens must be non-negative");
  Require(c.mlp_ratio > 0, "dino.mlp_ratio must be positive");
  Require(c.rope_theta > 0, "dino.rope_theta must be positive");
  Require(c.eps > 0, "dino.eps must be positive");
  const int64_t d = c.embed_dim;
  const int64_t hidden = static_cast<int64_t>(static_cast<double>(d) * c.mlp_ratio);  // int() as in Python.

  embeddings_ = register_module("embeddings", std::make_shared<torch::nn::Module>());
  cls_token_ = embeddings_->register_parameter("cls_token", FrozenZeros({1, 1, d}));
  mask_token_ = embeddings_->register_parameter("mask_token", FrozenZeros({1, 1, d}));
  patch_embeddings_ = embeddings_->register_module(
      "patch_embeddings", torch::nn::Conv2d(torch::nn::Conv2dOptions(3, d, c.patch_size).stride(c.patch_size)));
  register_tokens_ = embeddings_->register_parameter("register_tokens", FrozenZeros({1, c.num_register_tokens, d}));

  auto layers = register_module("layer", torch::nn::ModuleList());
  for (int i = 0; i < c.num_layers; ++i) {
    blocks_.push_back(std::make_shared<DinoBlockImpl>(d, c.num_heads, hidden, c.eps));
    layers->push_back(blocks_.back());
  }
  norm_ = register_module("norm", torch::nn::LayerNorm(torch::nn::LayerNormOptions({d}).eps(c.eps)));

  // Deterministic start (no random init): an unloaded encoder gives finite, reproducible output.
  torch::NoGradGuard no_grad;
  for (auto& p : parameters()) {
    p.zero_();
    p.set_requires_grad(false);
  }
  for (auto& item : named_parameters()) {
    const auto& name = item.key();
    if (name.size() > 7 && name.compare(name.size() - 7, 7, ".weight") == 0 && item.value().dim() == 1) {
      item.value().fill_(1.0);  // LayerNorm weights.
    }
  }
}

DinoEncoderImpl::~DinoEncoderImpl() = default;

bool DinoEncoderImpl::RecordsGradients() const {
  return torch::GradMode::is_enabled() && patch_embeddings_->weight.requires_grad();
}

DinoEncoderImpl::Rope DinoEncoderImpl::RopeFor(int64_t grid_h, int64_t grid_w, const torch::Tensor& like) const {
  const auto device = like.device();
  RopeKey key{grid_h, grid_w, static_cast<int>(like.scalar_type()), static_cast<int>(device.type()),
              static_cast<int>(device.index())};
  {
    std::lock_guard<std::mutex> lock(rope_mu_);
    auto it = rope_cache_.find(key);
    if (it != rope_cache_.end()) return it->second;
  }
  // Built outside the lock (cheap, deterministic): a concurrent duplicate build is harmless. Never as
  // inference tensors, which a later fine-tuning pass with autograd could not save for backward.
  c10::InferenceMode not_inference(false);
  torch::NoGradGuard no_grad;
  auto [cos, sin] = DinoRopeTables(grid_h, grid_w, head_dim_, config_.rope_theta);
  const int64_t prefix = 1 + config_.num_register_tokens, hd = head_dim_;
  auto full_cos = torch::cat({torch::ones({prefix, hd}), cos}, 0);
  auto sign = torch::cat({-torch::ones({hd / 2}), torch::ones({hd / 2})}).view({1, hd});
  auto full_sin = torch::cat({torch::zeros({prefix, hd}), sin * sign}, 0);
  // Slot 0 rotates q, slot 1 rotates k. Where attention does not apply 1/sqrt(head_dim) itself, q
  // takes it here, for free.
  const double q_scale = kAttentionScales ? 1.0 : 1.0 / std::sqrt(static_cast<double>(hd));
  Rope rope;
  rope.cos = torch::stack({full_cos * q_scale, full_cos}, 1).unsqueeze(2).to(device, like.scalar_type());
  rope.sin = torch::stack({full_sin * q_scale, full_sin}, 1).unsqueeze(2).to(device, like.scalar_type());
  std::lock_guard<std::mutex> lock(rope_mu_);
  if (rope_cache_.size() >= 16) rope_cache_.clear();  // Bound memory if callers vary frame sizes.
  return rope_cache_.emplace(key, rope).first->second;
}

void DinoEncoderImpl::CheckFrames(const torch::Tensor& images, const char* what) const {
  Require(images.defined() && images.dim() == 4 && images.size(1) == 3,
          std::string(what) + ": images must be [N, 3, H, W], got " +
              (images.defined() ? ShapeString(images.sizes()) : std::string("undefined")));
  Require(images.is_floating_point(), std::string(what) + ": images must be a floating-point tensor");
  const int64_t p = config_.patch_size;
  Require(images.size(2) > 0 && images.size(3) > 0 && images.size(2) % p == 0 && images.size(3) % p == 0,
          std::string(what) + ": image height and width must be positive multiples of dino.patch_size=" +
              std::to_string(p) + ", got " + std::to_string(images.size(2)) + "x" + std::to_string(images.size(3)));
}

torch::Tensor DinoEncoderImpl::ForwardFeatures(const torch::Tensor& images,
                                               std::vector<torch::Tensor>* per_layer_hidden) const {
  CheckFrames(images, "DinoEncoder::ForwardFeatures");
  torch::AutoGradMode grad_mode(RecordsGradients());
  const auto& w = patch_embeddings_->weight;
  const int64_t n = images.size(0), p = config_.patch_size, d = config_.embed_dim;
  const int64_t gh = images.size(2) / p, gw = images.size(3) / p;
  const int64_t seq = 1 + config_.num_register_tokens + gh * gw;
  if (n == 0) {
    auto empty = torch::empty({0, seq, d}, w.options());
    if (per_layer_hidden) per_layer_hidden->insert(per_layer_hidden->end(), blocks_.size(), empty);
    return empty;
  }

  // ((x + 1) / 2 - mean) / std as one affine map per channel: x * (0.5 / std) + (0.5 - mean) / std.
  const auto norm_opts = torch::TensorOptions().dtype(NormaliseDtype(w.scalar_type())).device(w.device());
  static const double kMean[3] = {0.485, 0.456, 0.406}, kStd[3] = {0.229, 0.224, 0.225};
  auto scale = torch::tensor({0.5 / kStd[0], 0.5 / kStd[1], 0.5 / kStd[2]}, torch::kFloat64).view({1, 3, 1, 1});
  auto shift = torch::tensor({(0.5 - kMean[0]) / kStd[0], (0.5 - kMean[1]) / kStd[1], (0.5 - kMean[2]) / kStd[2]},
                             torch::kFloat64)
                   .view({1, 3, 1, 1});
  auto pixels = torch::addcmul(shift.to(norm_opts), images.to(norm_opts), scale.to(norm_opts)).to(w.scalar_type());

  auto patches = at::conv2d(pixels, w, patch_embeddings_->bias, {p, p});  // [N, D, gh, gw]
  auto x = torch::cat({cls_token_.expand({n, 1, d}), register_tokens_.expand({n, config_.num_register_tokens, d}),
                       patches.flatten(2).transpose(1, 2)},
                      1);
  auto rope = RopeFor(gh, gw, x);
  for (const auto& block : blocks_) {
    x = block->Forward(x, rope.cos, rope.sin);
    if (per_layer_hidden) per_layer_hidden->push_back(x);
  }
  return at::layer_norm(x, {d}, norm_->weight, norm_->bias, config_.eps);
}

torch::Tensor DinoEncoderImpl::EncodeFrames(const torch::Tensor& images,
                                            const c10::optional<std::array<int64_t, 2>>& resize_to) const {
  Require(images.defined() && images.dim() == 4 && images.size(1) == 3,
          "DinoEncoder::EncodeFrames: images must be [N, 3, H, W], got " +
              (images.defined() ? ShapeString(images.sizes()) : std::string("undefined")));
  torch::AutoGradMode grad_mode(RecordsGradients());
  torch::Tensor frames = images;
  if (resize_to && ((*resize_to)[0] != images.size(2) || (*resize_to)[1] != images.size(3))) {
    Require((*resize_to)[0] > 0 && (*resize_to)[1] > 0, "DinoEncoder::EncodeFrames: resize_to must be positive");
    Require(images.is_floating_point(), "DinoEncoder::EncodeFrames: images must be a floating-point tensor");
    if (images.size(0) == 0) {
      frames = images.new_empty({0, 3, (*resize_to)[0], (*resize_to)[1]});
    } else {
      frames =
          torch::nn::functional::interpolate(images, torch::nn::functional::InterpolateFuncOptions()
                                                         .size(std::vector<int64_t>{(*resize_to)[0], (*resize_to)[1]})
                                                         .mode(torch::kBilinear)
                                                         .align_corners(false));
    }
  }
  CheckFrames(frames, "DinoEncoder::EncodeFrames");
  const int64_t n = frames.size(0), p = config_.patch_size;
  const int64_t gh = frames.size(2) / p, gw = frames.size(3) / p;
  auto tokens = ForwardFeatures(frames);
  auto patch = tokens.narrow(1, 1 + config_.num_register_tokens, gh * gw);  // [N, P, D]
  return patch.transpose(1, 2).reshape({n, config_.embed_dim, gh, gw}).contiguous();
}

torch::Tensor DinoEncoderImpl::EncodeVideo(const torch::Tensor& video) const {
  Require(video.defined() && video.dim() == 5 && video.size(1) == 3,
          "DinoEncoder::EncodeVideo: video must be [B, 3, T, H, W], got " +
              (video.defined() ? ShapeString(video.sizes()) : std::string("undefined")));
  torch::AutoGradMode grad_mode(RecordsGradients());
  const int64_t b = video.size(0), t = video.size(2), p = config_.patch_size;
  auto frames = video.permute({0, 2, 1, 3, 4}).reshape({b * t, 3, video.size(3), video.size(4)});
  CheckFrames(frames, "DinoEncoder::EncodeVideo");
  const int64_t gh = frames.size(2) / p, gw = frames.size(3) / p;
  auto tokens = ForwardFeatures(frames);
  auto patch = tokens.narrow(1, 1 + config_.num_register_tokens, gh * gw);  // [B*T, P, D]
  return patch.reshape({b, t, gh, gw, config_.embed_dim}).permute({0, 4, 1, 2, 3}).contiguous();
}

// ---------------------------------------------------------------------------------------------
// Loading.

namespace {

struct Remapped {
  TensorMap tensors;
  std::map<std::string, std::string> source;  // Native name -> timm name it came from.
};

// timm DINOv3 (Eva) naming -> native naming. Keys that are not recognised keep their name, so the
// strict check reports them as unexpected.
Remapped RemapTimm(const TensorMap& file, const TensorMap& targets, const std::string& what,
                   std::vector<std::string>* mismatched) {
  Remapped out;
  auto put = [&](const std::string& native, const torch::Tensor& value, const std::string& from) {
    out.tensors[native] = value;
    out.source[native] = from;
  };
  for (const auto& [key, value] : file) {
    static const std::map<std::string, std::string> kTop = {
        {"cls_token", "embeddings.cls_token"},
        {"reg_token", "embeddings.register_tokens"},
        {"patch_embed.proj.weight", "embeddings.patch_embeddings.weight"},
        {"patch_embed.proj.bias", "embeddings.patch_embeddings.bias"},
        {"norm.weight", "norm.weight"},
        {"norm.bias", "norm.bias"}};
    auto top = kTop.find(key);
    if (top != kTop.end()) {
      put(top->second, value, key);
      continue;
    }
    const auto dot = key.find('.', 7);
    if (key.compare(0, 7, "blocks.") != 0 || dot == std::string::npos) {
      out.tensors[key] = value;
      continue;
    }
    const std::string prefix = "layer." + key.substr(7, dot - 7) + ".";
    const std::string suffix = key.substr(dot + 1);
    static const std::map<std::string, std::string> kBlock = {{"attn.proj.weight", "attention.o_proj.weight"},
                                                              {"attn.proj.bias", "attention.o_proj.bias"},
                                                              {"mlp.fc1.weight", "mlp.up_proj.weight"},
                                                              {"mlp.fc1.bias", "mlp.up_proj.bias"},
                                                              {"mlp.fc2.weight", "mlp.down_proj.weight"},
                                                              {"mlp.fc2.bias", "mlp.down_proj.bias"},
                                                              {"gamma_1", "layer_scale1.lambda1"},
                                                              {"gamma_2", "layer_scale2.lambda1"},
                                                              {"norm1.weight", "norm1.weight"},
                                                              {"norm1.bias", "norm1.bias"},
                                                              {"norm2.weight", "norm2.weight"},
                                                              {"norm2.bias", "norm2.bias"}};
    auto mapped = kBlock.find(suffix);
    if (mapped != kBlock.end()) {
      put(prefix + mapped->second, value, key);
    } else if (suffix == "attn.qkv.weight" || suffix == "attn.qkv.bias") {
      const bool is_weight = suffix == "attn.qkv.weight";
      auto q_target = targets.find(prefix + "attention.q_proj.weight");
      if (q_target == targets.end()) {  // A block the model does not have: report it as unexpected.
        out.tensors[key] = value;
        continue;
      }
      const int64_t d = q_target->second.size(0), in = q_target->second.size(1);
      const std::vector<int64_t> want = is_weight ? std::vector<int64_t>{3 * d, in} : std::vector<int64_t>{3 * d};
      if (value.sizes() != c10::IntArrayRef(want)) {
        mismatched->push_back(key + ": file " + ShapeString(value.sizes()) + ", model " + ShapeString(want) +
                              " (q|k|v rows)");
        continue;
      }
      auto parts = value.chunk(3, 0);
      const std::string kind = is_weight ? "weight" : "bias";
      put(prefix + "attention.q_proj." + kind, parts[0], key);
      put(prefix + "attention.v_proj." + kind, parts[2], key);
      if (is_weight) {
        put(prefix + "attention.k_proj.weight", parts[1], key);
      } else if (parts[1].abs().max().item<double>() > 0) {
        std::cerr << "warning: " << what << ": ignoring non-zero k bias " << key
                  << " (the DINOv3 key projection has no bias)\n";
      }
    } else {
      out.tensors[key] = value;
    }
  }
  return out;
}

}  // namespace

void LoadDinoWeights(DinoEncoderImpl& model, const TensorMap& file, const std::string& what) {
  bool timm = false;
  for (const auto& item : file) timm = timm || item.first.compare(0, 7, "blocks.") == 0;
  if (!timm) {
    // mask_token plays no part in the forward pass; tolerate its absence like the timm path.
    TensorMap tensors = file;
    if (!tensors.count("embeddings.mask_token")) {
      tensors.emplace("embeddings.mask_token", torch::zeros({1, 1, model.config().embed_dim}));
    }
    LoadStrict(model, tensors, what);
    return;
  }

  const TensorMap targets = StateDict(model);
  std::vector<std::string> mismatched, unexpected;
  Remapped remapped = RemapTimm(file, targets, what, &mismatched);
  auto label = [&](const std::string& native) {
    auto it = remapped.source.find(native);
    return it == remapped.source.end() || it->second == native ? native : it->second + " (-> " + native + ")";
  };
  for (const auto& [name, value] : remapped.tensors) {
    auto target = targets.find(name);
    if (target == targets.end()) {
      unexpected.push_back(label(name));
    } else if (value.sizes() != target->second.sizes()) {
      mismatched.push_back(label(name) + ": file " + ShapeString(value.sizes()) + ", model " +
                           ShapeString(target->second.sizes()));
    }
  }
  if (!unexpected.empty() || !mismatched.empty()) {
    std::ostringstream out;
    out << what << ": weights do not match the model (timm naming)";
    auto list = [&](const char* title, const std::vector<std::string>& names) {
      if (names.empty()) return;
      out << "\n  " << title << " (" << names.size() << "):";
      for (const auto& name : names) out << "\n    " << name;
    };
    list("unexpected keys", unexpected);
    list("shape mismatches", mismatched);
    throw WeightError(out.str());
  }
  // timm checkpoints without qkv bias and without mask_token: those are zeros (as in the official).
  for (const auto& [name, target] : targets) {
    if (absl::EndsWith(name, "attention.q_proj.bias") || absl::EndsWith(name, "attention.v_proj.bias") ||
        name == "embeddings.mask_token") {
      remapped.tensors.emplace(name, torch::zeros(target.sizes()));
    }
  }
  LoadStrict(model, remapped.tensors, what + " (timm naming)");
}

}  // namespace stwam
