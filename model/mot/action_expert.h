// The action expert: a DiT over the noisy action chunk, one token per future step.
#pragma once

#include "model/mot/expert.h"

namespace stwam {

class ActionExpertImpl : public ExpertImpl {
 public:
  ActionExpertImpl(const ExpertConfig& expert, const MoTConfig& mot);

  // Noisy actions [B, H, action_dim] -> tokens [B, H, hidden].
  torch::Tensor EmbedActions(const torch::Tensor& actions);
  RopeTable Rope(int64_t horizon) const;
  // Output tokens -> velocity [B, H, action_dim]. The action head is a plain Linear (no modulation).
  torch::Tensor Head(const torch::Tensor& tokens);

 private:
  torch::nn::Linear action_encoder_{nullptr}, head_{nullptr};
};
TORCH_MODULE(ActionExpert);

}  // namespace stwam
