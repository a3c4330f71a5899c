#include "model/mot/action_expert.h"

namespace stwam {

ActionExpertImpl::ActionExpertImpl(const ExpertConfig& expert, const MoTConfig& mot) : ExpertImpl(expert, mot) {
  action_encoder_ = register_module("action_encoder", torch::nn::Linear(expert.in_dim, expert.hidden_dim));
  head_ = register_module("head", torch::nn::Linear(expert.hidden_dim, expert.out_dim));
}

torch::Tensor ActionExpertImpl::EmbedActions(const torch::Tensor& actions) { return Project(action_encoder_, actions); }

RopeTable ActionExpertImpl::Rope(int64_t horizon) const { return Rope1D(horizon, mot_.head_dim, mot_.rope_theta); }

torch::Tensor ActionExpertImpl::Head(const torch::Tensor& tokens) { return Project(head_, tokens); }

}  // namespace stwam
