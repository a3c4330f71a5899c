#include "model/mot/expert.h"

#include <string>

namespace stwam {

ExpertImpl::ExpertImpl(const ExpertConfig& expert, const MoTConfig& mot) : expert_(expert), mot_(mot) {
  const int64_t hidden = expert.hidden_dim;
  text_embedding_ = register_module("text_embedding", Mlp(mot.text_dim, hidden, hidden, Activation::kGeluTanh));
  time_embedding_ = register_module("time_embedding", Mlp(mot.freq_dim, hidden, hidden, Activation::kSilu));
  time_projection_ = register_module("time_projection", TimeProjection(hidden, 6));
  auto blocks = register_module("blocks", std::make_shared<torch::nn::Module>());
  for (int i = 0; i < mot.num_layers; ++i) {
    blocks_.push_back(blocks->register_module(std::to_string(i),
                                              DiTBlock(hidden, expert.ffn_dim, mot.num_heads, mot.head_dim, mot.eps)));
  }
}

void ExpertImpl::EmbedTimesteps(const torch::Tensor& timesteps, ExpertState* state) {
  const auto dtype = time_embedding_->parameters()[0].scalar_type();
  auto flat = timesteps.to(dtype).reshape({-1});
  auto t = time_embedding_->forward(SinusoidalEmbedding(mot_.freq_dim, flat));  // [N, hidden]
  auto t_mod = time_projection_->forward(t);                                    // [N, 6*hidden]
  const int64_t hidden = expert_.hidden_dim;
  if (timesteps.dim() == 2) {
    state->t_emb = t.view({timesteps.size(0), timesteps.size(1), hidden});
    state->t_mod = t_mod.view({timesteps.size(0), timesteps.size(1), 6, hidden});
  } else {
    state->t_emb = t;
    state->t_mod = t_mod.view({-1, 6, hidden});
  }
}

void ExpertImpl::EmbedContext(const torch::Tensor& context, const torch::Tensor& mask, ExpertState* state) {
  auto embedded = text_embedding_->forward(context);
  state->context.clear();
  for (auto& block : blocks_) state->context.push_back(block->ProjectContext(embedded, mask));
}

ModulatedHeadImpl::ModulatedHeadImpl(int64_t hidden_dim, int64_t out_dim, double eps) : eps_(eps) {
  head_ = register_module("head", torch::nn::Linear(hidden_dim, out_dim));
  modulation_ = register_parameter("modulation", torch::randn({1, 2, hidden_dim}) / std::sqrt(double(hidden_dim)));
}

torch::Tensor ModulatedHeadImpl::forward(const torch::Tensor& x, const torch::Tensor& t) {
  auto mod = modulation_.to(t.scalar_type());  // [1, 2, D]
  torch::Tensor shift, scale;
  if (t.dim() == 3) {  // Per token: [B, S, D] -> [B, S, 2, D].
    auto m = mod.unsqueeze(0) + t.unsqueeze(2);
    shift = m.select(2, 0);
    scale = m.select(2, 1);
  } else {  // Per sample: [B, D] -> [B, 2, D].
    auto m = mod + t.unsqueeze(1);
    shift = m.slice(1, 0, 1);
    scale = m.slice(1, 1, 2);
  }
  return head_->forward(PlainLayerNorm(x, eps_) * (1 + scale) + shift);
}

}  // namespace stwam
