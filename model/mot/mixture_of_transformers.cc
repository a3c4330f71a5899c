#include "model/mot/mixture_of_transformers.h"

namespace stwam {

MixtureOfTransformersImpl::MixtureOfTransformersImpl(const MoTConfig& config) : config_(config) {
  auto mixtures = register_module("mixtures", std::make_shared<torch::nn::Module>());
  video_ = mixtures->register_module("video", std::make_shared<VideoExpertImpl>(config.video, config));
  dino_ = mixtures->register_module("dino", std::make_shared<SemanticExpertImpl>(config.dino, config));
  action_ = mixtures->register_module("action", std::make_shared<ActionExpertImpl>(config.action, config));
}

std::vector<torch::Tensor> MixtureOfTransformersImpl::RunLayers(const std::vector<Participant>& parts,
                                                                const torch::Tensor& mask,
                                                                const StaticPrefixCache* prefix,
                                                                StaticPrefixCache* record, bool finish_last_layer) {
  std::vector<torch::Tensor> xs;
  for (const auto& p : parts) xs.push_back(p.state->tokens);
  const size_t layers = static_cast<size_t>(config_.num_layers);
  std::vector<LayerModulation> mods(parts.size());
  std::vector<torch::Tensor> qs(parts.size()), ks(parts.size()), vs(parts.size());
  std::vector<int64_t> lengths;
  for (const auto& x : xs) lengths.push_back(x.size(1));

  for (size_t layer = 0; layer < layers; ++layer) {
    for (size_t i = 0; i < parts.size(); ++i) {
      auto& block = parts[i].expert->block(layer);
      const ExpertState& st = *parts[i].state;
      mods[i] = st.layer_mods.empty() ? block.SplitModulation(st.t_mod) : st.layer_mods[layer];
      auto in = block.BeginLayer(xs[i], mods[i], parts[i].state->rope);
      qs[i] = std::move(in.q);
      ks[i] = std::move(in.k);
      vs[i] = std::move(in.v);
    }
    auto q = parts.size() == 1 ? qs[0] : torch::cat(qs, 1);
    auto k = parts.size() == 1 ? ks[0] : torch::cat(ks, 1);
    auto v = parts.size() == 1 ? vs[0] : torch::cat(vs, 1);
    if (record) record->Append(k, v);
    if (prefix) {
      k = torch::cat({prefix->k(layer), k}, 1);
      v = torch::cat({prefix->v(layer), v}, 1);
    }
    if (!finish_last_layer && layer + 1 == layers) break;
    auto attention = MultiHeadAttention(q, k, v, config_.num_heads, mask);
    int64_t start = 0;
    for (size_t i = 0; i < parts.size(); ++i) {
      auto slice = parts.size() == 1 ? attention : attention.slice(1, start, start + lengths[i]);
      start += lengths[i];
      xs[i] = parts[i].expert->block(layer).FinishLayer(xs[i], slice, mods[i], parts[i].state->context.at(layer));
    }
  }
  return xs;
}

StaticPrefixCache MixtureOfTransformersImpl::PrefillStatic(const ExpertState& video, const ExpertState& dino,
                                                           const torch::Tensor& mask) {
  StaticPrefixCache cache;
  RunLayers({{video_.get(), &video}, {dino_.get(), &dino}}, mask, nullptr, &cache, /*finish_last_layer=*/false);
  return cache;
}

torch::Tensor MixtureOfTransformersImpl::ForwardActionCached(const StaticPrefixCache& prefix, const ExpertState& action,
                                                             const torch::Tensor& mask) {
  TORCH_CHECK(prefix.layers() == static_cast<size_t>(config_.num_layers), "static cache has ", prefix.layers(),
              " layers, model has ", config_.num_layers);
  return RunLayers({{action_.get(), &action}}, mask, &prefix, nullptr, /*finish_last_layer=*/true)[0];
}

std::vector<torch::Tensor> MixtureOfTransformersImpl::ForwardJoint(const ExpertState& video, const ExpertState& dino,
                                                                   const ExpertState& action,
                                                                   const torch::Tensor& mask) {
  return RunLayers({{video_.get(), &video}, {dino_.get(), &dino}, {action_.get(), &action}}, mask, nullptr, nullptr,
                   /*finish_last_layer=*/true);
}

}  // namespace stwam
