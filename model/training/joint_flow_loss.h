// ST-WAM's joint flow-matching objective (official FastWAMVAEDinoMoT.training_loss): the video
// (VAE) and semantic (DINO) experts denoise the future frames of a clip with one shared timestep,
// the action expert denoises the action chunk with an independent one, all three in one joint
// attention under the tri-branch training mask.
#pragma once

#include <torch/torch.h>

#include <optional>

#include "model/flow_scheduler.h"
#include "model/mot/mixture_of_transformers.h"

namespace stwam {

// One batch of training clips, already encoded (latent-cache path), on the model's device.
struct TrainingBatch {
  torch::Tensor vae_latents;         // [B, z_dim, F, h, w] normalised VAE latents of the clip; frame 0 = current frame.
  torch::Tensor dino_latents;        // [B, dino_dim, T, h, w] DINO latents of every clip frame, T = 1 + 4 (F - 1).
  torch::Tensor actions;             // [B, H, action_dim] normalised actions.
  torch::Tensor action_is_pad;       // Optional bool [B, H]: steps past the end of the episode.
  torch::Tensor image_is_pad;        // Optional bool [B, T]: clip frames past the end of the episode.
  torch::Tensor context_video_dino;  // [B, L, text_dim]: text tokens | proprio token.
  torch::Tensor context_action;  // [B, L', text_dim]: text | proprio | CAIR intent tokens (or = context_video_dino).
  torch::Tensor context_mask;    // Optional bool [B, L] (true = visible).
  torch::Tensor context_action_mask;  // Optional bool [B, L'].
};

// The random draws of one loss evaluation. Any field left undefined is drawn: timesteps from the
// scheduler's shifted training distribution, noises as standard normals shaped like the data.
struct FlowDraws {
  torch::Tensor timestep_video;   // [B], shared by the VAE and DINO streams.
  torch::Tensor timestep_action;  // [B].
  torch::Tensor noise_vae, noise_dino, noise_action;
  // Training-time RTC: int64 [B] delays d, each in [0, rtc_max_delay]; drawn uniformly when undefined
  // and the loss has rtc_max_delay > 0. Ignored (all zero) otherwise.
  torch::Tensor action_delay;
};

struct JointLossWeights {
  double video = 1.0, dino = 0.02, action = 1.0;  // The paper's lambdas.
};

struct JointLoss {
  torch::Tensor total;                // 0-d: weights.video * video + weights.dino * dino + weights.action * action.
  torch::Tensor video, dino, action;  // 0-d raw (unweighted) terms, each already time-weighted by w(t).
  torch::Tensor pred_vae, pred_dino, pred_action;  // Predicted velocities (all frames; frame 0 is not scored).
  torch::Tensor weight_video, weight_action;       // w(t) per sample.
  torch::Tensor action_delay;                      // int64 [B] prefix lengths used (zeros without RTC).
};

class JointFlowLoss {
 public:
  // `mot` is shared with the caller (the trainer optimises its parameters). `temporal_factor` is the
  // VAE's temporal compression (4: latent frame k >= 1 covers clip frames 4k-3 .. 4k). With
  // `rtc_max_delay` D > 0 (training-time RTC, ModelConfig::rtc) each sample's first d ~ U{0..D} actions
  // enter clean, at flow time 0, and are left out of the action loss. Throws std::invalid_argument for
  // temporal_factor < 1 or a negative D.
  JointFlowLoss(MixtureOfTransformers mot, FlowMatchScheduler scheduler, JointLossWeights weights = {},
                int64_t temporal_factor = 4, int64_t rtc_max_delay = 0);

  // The loss of `batch` with autograd enabled (unless the caller disabled it). `draws` overrides
  // random draws (parity tests); `generator` seeds the rest. Throws std::invalid_argument naming the
  // field for inconsistent shapes (a delay of H or more included). Not thread-safe (shares the module).
  JointLoss Compute(const TrainingBatch& batch, const FlowDraws& draws = {},
                    std::optional<at::Generator> generator = std::nullopt);

 private:
  // Throws std::invalid_argument naming the first inconsistent field of `batch`.
  void CheckBatch(const TrainingBatch& batch) const;

  MixtureOfTransformers mot_;
  FlowMatchScheduler scheduler_;
  JointLossWeights weights_;
  int64_t temporal_factor_;
  int64_t rtc_max_delay_;
};

}  // namespace stwam
