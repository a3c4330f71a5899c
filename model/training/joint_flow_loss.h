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
};

struct JointLossWeights {
  double video = 1.0, dino = 0.02, action = 1.0;  // The paper's lambdas.
};

struct JointLoss {
  torch::Tensor total;                // 0-d: weights.video * video + weights.dino * dino + weights.action * action.
  torch::Tensor video, dino, action;  // 0-d raw (unweighted) terms, each already time-weighted by w(t).
  torch::Tensor pred_vae, pred_dino, pred_action;  // Predicted velocities (all frames; frame 0 is not scored).
  torch::Tensor weight_video, weight_action;       // w(t) per sample.
};

class JointFlowLoss {
 public:
  // `mot` is shared with the caller (the trainer optimises its parameters). `temporal_factor` is the
  // VAE's temporal compression (4: latent frame k >= 1 covers clip frames 4k-3 .. 4k).
  JointFlowLoss(MixtureOfTransformers mot, FlowMatchScheduler scheduler, JointLossWeights weights = {},
                int64_t temporal_factor = 4);

  // The loss of `batch` with autograd enabled (unless the caller disabled it). `draws` overrides
  // random draws (parity tests); `generator` seeds the rest. Throws std::invalid_argument naming the
  // field for inconsistent shapes. Not thread-safe (shares the module).
  JointLoss Compute(const TrainingBatch& batch, const FlowDraws& draws = {},
                    std::optional<at::Generator> generator = std::nullopt);

 private:
  MixtureOfTransformers mot_;
  FlowMatchScheduler scheduler_;
  JointLossWeights weights_;
  int64_t temporal_factor_;
};

}  // namespace stwam
