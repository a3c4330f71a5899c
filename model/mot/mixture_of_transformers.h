// The three-branch Mixture-of-Transformers: video (VAE tokens) | semantic (DINO tokens) | action.
// Every expert keeps its own weights; per layer the q/k/v of all participating experts are
// concatenated along the sequence and go through ONE attention, then split back.
#pragma once

#include <torch/torch.h>

#include <vector>

#include "model/config.h"
#include "model/mot/action_expert.h"
#include "model/mot/kv_cache.h"
#include "model/mot/semantic_expert.h"
#include "model/mot/video_expert.h"

namespace stwam {

class MixtureOfTransformersImpl : public torch::nn::Module {
 public:
  // Registers the experts as mixtures.video / mixtures.dino / mixtures.action (checkpoint names).
  explicit MixtureOfTransformersImpl(const MoTConfig& config);

  VideoExpertImpl& video() { return *video_; }
  SemanticExpertImpl& dino() { return *dino_; }
  ActionExpertImpl& action() { return *action_; }
  const MoTConfig& config() const { return config_; }

  // Runs the video and semantic experts jointly over their (clean, current-frame) tokens and
  // records every layer's K/V. `mask` is a bool [S, S] over [video | dino] tokens, undefined =
  // all visible. The last layer's post-attention update is skipped: nothing reads it.
  StaticPrefixCache PrefillStatic(const ExpertState& video, const ExpertState& dino, const torch::Tensor& mask);

  // The action expert through all layers, attending to [cached prefix | action tokens]. `mask` is
  // the action rows of the joint mask, bool [S_action, S_prefix + S_action]; undefined = all visible.
  // Returns the action tokens after the last layer.
  torch::Tensor ForwardActionCached(const StaticPrefixCache& prefix, const ExpertState& action,
                                    const torch::Tensor& mask);

  // All three experts jointly with a bool [S, S] mask over [video | dino | action] (undefined = all
  // visible). Returns each expert's output tokens, in that order. Used by uncached inference and
  // training.
  std::vector<torch::Tensor> ForwardJoint(const ExpertState& video, const ExpertState& dino, const ExpertState& action,
                                          const torch::Tensor& mask);

 private:
  struct Participant {
    ExpertImpl* expert;
    const ExpertState* state;
  };
  // The shared layer loop. With `prefix`, its K/V are prepended to the participants' own; with
  // `record`, every layer's concatenated K/V are stored. `finish_last_layer` = false skips the
  // final post-attention update.
  std::vector<torch::Tensor> RunLayers(const std::vector<Participant>& parts, const torch::Tensor& mask,
                                       const StaticPrefixCache* prefix, StaticPrefixCache* record,
                                       bool finish_last_layer);

  MoTConfig config_;
  std::shared_ptr<VideoExpertImpl> video_;
  std::shared_ptr<SemanticExpertImpl> dino_;
  std::shared_ptr<ActionExpertImpl> action_;
};
TORCH_MODULE(MixtureOfTransformers);

}  // namespace stwam
