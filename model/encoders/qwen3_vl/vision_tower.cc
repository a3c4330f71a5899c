#include "model/encoders/qwen3_vl/vision_tower.h"

#include <algorithm>
#include <cmath>
#include <numeric>

#include "model/encoders/qwen3_vl/text_decoder.h"

namespace stwam {

namespace {

torch::Tensor RotateHalf(const torch::Tensor& x) {
  const int64_t half = x.size(-1) / 2;
  return torch::cat({-x.slice(-1, half), x.slice(-1, 0, half)}, -1);
}

// LayerNorm -> (group merge^2 tokens) -> Linear -> GELU (erf) -> Linear. The final merger normalises
// each token before grouping; the DeepStack mergers normalise the grouped vector.
class PatchMergerImpl : public torch::nn::Module {
 public:
  PatchMergerImpl(const VlmConfig& c, bool postshuffle_norm)
      : grouped_(int64_t{c.vision_dim} * c.spatial_merge_size * c.spatial_merge_size), postshuffle_(postshuffle_norm) {
    norm = register_module(
        "norm", torch::nn::LayerNorm(torch::nn::LayerNormOptions({postshuffle_ ? grouped_ : c.vision_dim}).eps(1e-6)));
    linear_fc1 = register_module("linear_fc1", torch::nn::Linear(grouped_, grouped_));
    linear_fc2 = register_module("linear_fc2", torch::nn::Linear(grouped_, c.hidden_dim));
  }
  torch::Tensor forward(const torch::Tensor& x) {  // [N, dim] -> [N / merge^2, hidden]
    auto y = postshuffle_ ? norm(x.reshape({-1, grouped_})) : norm(x).reshape({-1, grouped_});
    return linear_fc2(torch::gelu(linear_fc1(y)));
  }
  torch::nn::LayerNorm norm{nullptr};
  torch::nn::Linear linear_fc1{nullptr}, linear_fc2{nullptr};

 private:
  int64_t grouped_;
  bool postshuffle_;
};
TORCH_MODULE(PatchMerger);

class VisionBlockImpl : public torch::nn::Module {
 public:
  explicit VisionBlockImpl(const VlmConfig& c) : heads_(c.vision_heads), dim_(c.vision_dim) {
    norm1 = register_module("norm1", torch::nn::LayerNorm(torch::nn::LayerNormOptions({dim_}).eps(1e-6)));
    norm2 = register_module("norm2", torch::nn::LayerNorm(torch::nn::LayerNormOptions({dim_}).eps(1e-6)));
    auto attn = register_module("attn", std::make_shared<torch::nn::Module>());
    qkv = attn->register_module("qkv", torch::nn::Linear(dim_, 3 * dim_));
    proj = attn->register_module("proj", torch::nn::Linear(dim_, dim_));
    auto mlp = register_module("mlp", std::make_shared<torch::nn::Module>());
    linear_fc1 = mlp->register_module("linear_fc1", torch::nn::Linear(dim_, c.vision_ffn_dim));
    linear_fc2 = mlp->register_module("linear_fc2", torch::nn::Linear(c.vision_ffn_dim, dim_));
  }

  // x [N, dim], the images packed; cos/sin [N, head_dim] float32; `lengths` = patches per image.
  torch::Tensor forward(const torch::Tensor& x, const torch::Tensor& cos, const torch::Tensor& sin,
                        const std::vector<int64_t>& lengths) {
    const int64_t n = x.size(0), hd = dim_ / heads_;
    auto qkv_out = qkv(norm1(x)).view({n, 3, heads_, hd}).permute({1, 2, 0, 3});  // [3, H, N, hd]
    auto q = qkv_out[0], k = qkv_out[1], v = qkv_out[2];
    // Rotary in float32, as the reference does for the vision tower.
    auto qf = q.to(torch::kFloat32), kf = k.to(torch::kFloat32);
    q = (qf * cos + RotateHalf(qf) * sin).to(x.scalar_type());
    k = (kf * cos + RotateHalf(kf) * sin).to(x.scalar_type());
    auto a = AttendPerImage(q, k, v, lengths).transpose(0, 1).reshape({n, dim_});
    auto y = x + proj(a);
    return y + linear_fc2(torch::gelu(linear_fc1(norm2(y)), "tanh"));
  }

  torch::nn::LayerNorm norm1{nullptr}, norm2{nullptr};
  torch::nn::Linear qkv{nullptr}, proj{nullptr}, linear_fc1{nullptr}, linear_fc2{nullptr};

 private:
  // q, k, v [H, N, hd] -> [H, N, hd], each image's patches attending only to each other. Images of
  // one size go through one batched call.
  static torch::Tensor AttendPerImage(const torch::Tensor& q, const torch::Tensor& k, const torch::Tensor& v,
                                      const std::vector<int64_t>& lengths) {
    const bool uniform = std::all_of(lengths.begin(), lengths.end(), [&](int64_t l) { return l == lengths[0]; });
    if (uniform) {
      const int64_t count = static_cast<int64_t>(lengths.size()), h = q.size(0), hd = q.size(2);
      auto split = [&](const torch::Tensor& t) { return t.view({h, count, lengths[0], hd}).transpose(0, 1); };
      auto a = Qwen3VlAttend(split(q), split(k), split(v), torch::Tensor());  // [count, H, len, hd]
      return a.transpose(0, 1).reshape({h, -1, hd});
    }
    auto qs = q.split_with_sizes(lengths, 1), ks = k.split_with_sizes(lengths, 1), vs = v.split_with_sizes(lengths, 1);
    std::vector<torch::Tensor> parts;
    for (size_t i = 0; i < lengths.size(); ++i) parts.push_back(Qwen3VlAttend(qs[i], ks[i], vs[i], torch::Tensor()));
    return torch::cat(parts, 1);
  }

  int64_t heads_, dim_;
};
TORCH_MODULE(VisionBlock);

}  // namespace

torch::Tensor MergeOrderCoordinates(int64_t grid_h, int64_t grid_w, int64_t merge) {
  auto coords = torch::empty({grid_h * grid_w, 2}, torch::kInt64);
  auto acc = coords.accessor<int64_t, 2>();
  int64_t i = 0;
  for (int64_t bh = 0; bh < grid_h / merge; ++bh)
    for (int64_t bw = 0; bw < grid_w / merge; ++bw)
      for (int64_t ih = 0; ih < merge; ++ih)
        for (int64_t iw = 0; iw < merge; ++iw, ++i) {
          acc[i][0] = bh * merge + ih;
          acc[i][1] = bw * merge + iw;
        }
  return coords;
}

std::pair<torch::Tensor, torch::Tensor> PositionInterpolation(int64_t grid_h, int64_t grid_w, int64_t side) {
  // float32 linspace and truncation, exactly as the reference computes them.
  auto hs = torch::linspace(0, static_cast<double>(side - 1), grid_h, torch::kFloat32);
  auto ws = torch::linspace(0, static_cast<double>(side - 1), grid_w, torch::kFloat32);
  auto h0 = hs.to(torch::kInt64), w0 = ws.to(torch::kInt64);
  auto h1 = (h0 + 1).clamp_max(side - 1), w1 = (w0 + 1).clamp_max(side - 1);
  auto dh = (hs - h0.to(torch::kFloat32)).unsqueeze(1), dw = (ws - w0.to(torch::kFloat32)).unsqueeze(0);
  auto idx = [&](const torch::Tensor& h, const torch::Tensor& w) {
    return (h.unsqueeze(1) * side + w.unsqueeze(0)).flatten();
  };
  auto indices = torch::stack({idx(h0, w0), idx(h0, w1), idx(h1, w0), idx(h1, w1)});
  auto weights = torch::stack(
      {((1 - dh) * (1 - dw)).flatten(), ((1 - dh) * dw).flatten(), (dh * (1 - dw)).flatten(), (dh * dw).flatten()});
  return {indices, weights};
}

Qwen3VlVisionTowerImpl::Qwen3VlVisionTowerImpl(const VlmConfig& config) : config_(config) {
  auto pe = register_module("patch_embed", std::make_shared<torch::nn::Module>());
  patch_embed = pe.get();
  const int64_t p = config.patch_size;
  proj = pe->register_module(
      "proj", torch::nn::Conv3d(torch::nn::Conv3dOptions(3, config.vision_dim, {config.temporal_patch_size, p, p})
                                    .stride({config.temporal_patch_size, p, p})
                                    .bias(true)));
  pos_embed = register_module("pos_embed", torch::nn::Embedding(config.num_position_embeddings, config.vision_dim));
  blocks = register_module("blocks", torch::nn::ModuleList());
  for (int i = 0; i < config.vision_layers; ++i) blocks->push_back(VisionBlock(config));
  merger_ = register_module("merger", PatchMerger(config, /*postshuffle_norm=*/false).ptr());
  deepstack_merger_list = register_module("deepstack_merger_list", torch::nn::ModuleList());
  for (size_t i = 0; i < config.deepstack_layers.size(); ++i) {
    deepstack_merger_list->push_back(PatchMerger(config, /*postshuffle_norm=*/true));
  }
}

torch::Tensor Qwen3VlVisionTowerImpl::RotaryAngles(const std::vector<Qwen3VlGrid>& grids) const {
  const int64_t dim = config_.vision_dim / config_.vision_heads / 2;  // Rotary width per axis pair.
  auto inv_freq =
      1.0 / torch::pow(10000.0, torch::arange(0, dim, 2, torch::kInt64).to(torch::kFloat32) / static_cast<double>(dim));
  std::vector<torch::Tensor> parts;
  for (const auto& g : grids) {
    auto coords = MergeOrderCoordinates(g.h, g.w, config_.spatial_merge_size).to(torch::kFloat32);
    auto rows = coords.select(1, 0).unsqueeze(1) * inv_freq, cols = coords.select(1, 1).unsqueeze(1) * inv_freq;
    parts.push_back(torch::cat({rows, cols}, 1).repeat({g.t, 1}));
  }
  return torch::cat(parts, 0);
}

torch::Tensor Qwen3VlVisionTowerImpl::PositionEmbeddings(const std::vector<Qwen3VlGrid>& grids) {
  const auto& table = pos_embed->weight;
  const int64_t side = static_cast<int64_t>(std::lround(std::sqrt(config_.num_position_embeddings)));
  const int64_t m = config_.spatial_merge_size;
  std::vector<torch::Tensor> parts;
  for (const auto& g : grids) {
    auto [idx, w] = PositionInterpolation(g.h, g.w, side);
    auto corners = table.index_select(0, idx.flatten().to(table.device())).view({4, g.h * g.w, -1}) *
                   w.to(table.device(), table.scalar_type()).unsqueeze(-1);
    // Summed corner by corner in the reference's order.
    auto pos = corners[0] + corners[1] + corners[2] + corners[3];
    // Row-major patch order -> merge-block order, repeated over frames.
    pos = pos.view({g.h / m, m, g.w / m, m, -1}).permute({0, 2, 1, 3, 4}).reshape({g.h * g.w, -1});
    parts.push_back(pos.repeat({g.t, 1}));
  }
  return torch::cat(parts, 0);
}

Qwen3VlVisionOutput Qwen3VlVisionTowerImpl::forward(const torch::Tensor& pixel_values,
                                                    const std::vector<Qwen3VlGrid>& grids, bool trace) {
  const auto device = proj->weight.device();
  const auto dtype = proj->weight.scalar_type();
  std::vector<int64_t> lengths;
  for (const auto& g : grids) lengths.push_back(g.Patches());
  const int64_t n = std::accumulate(lengths.begin(), lengths.end(), int64_t{0});
  TORCH_CHECK(!grids.empty() && pixel_values.dim() == 2 && pixel_values.size(0) == n &&
                  pixel_values.size(1) == proj->weight[0].numel(),
              "Qwen3-VL vision tower: pixel_values must be [", n, ", ", proj->weight[0].numel(), "] for the grids");
  // The Conv3d with stride = kernel over one patch is a matrix product with the flattened kernel.
  auto x = torch::addmm(proj->bias, pixel_values.to(device, dtype), proj->weight.flatten(1).t());
  auto pos = PositionEmbeddings(grids);
  Qwen3VlVisionOutput out;
  if (trace) {
    out.patch_embeds = x;
    out.pos_embeds = pos;
  }
  x = x + pos;

  auto angles = RotaryAngles(grids).to(device);
  auto emb = torch::cat({angles, angles}, -1);
  auto cos = emb.cos(), sin = emb.sin();
  for (size_t i = 0; i < blocks->size(); ++i) {
    x = blocks[i]->as<VisionBlockImpl>()->forward(x, cos, sin, lengths);
    if (trace) out.block_outputs.push_back(x);
    for (size_t d = 0; d < config_.deepstack_layers.size(); ++d) {
      if (config_.deepstack_layers[d] == static_cast<int>(i)) {
        out.deepstack.push_back(deepstack_merger_list[d]->as<PatchMergerImpl>()->forward(x));
      }
    }
  }
  out.embeds = merger_->as<PatchMergerImpl>()->forward(x);
  return out;
}

}  // namespace stwam
