// Flow-matching sampling of an action chunk with the Mixture-of-Transformers: the conditioning
// (current-frame VAE/DINO tokens and the contexts) is prepared once, then N Euler steps integrate
// the predicted velocity from noise (sigma = 1) to actions (sigma = 0).
#pragma once

#include <torch/torch.h>

#include <vector>

#include "model/mot/mixture_of_transformers.h"

namespace stwam {

// Everything a batch of queries conditions on, on the model's device and dtype.
struct ActionConditioning {
  torch::Tensor vae_latents;          // [B, z_dim, 1, h, w] normalised VAE latents of the current frame.
  torch::Tensor dino_latents;         // [B, dino_dim, 1, h, w] DINO latents of the current frame.
  torch::Tensor context_video_dino;   // [B, L, text_dim]: text tokens | proprio token.
  torch::Tensor context_action;       // [B, L', text_dim]: text | proprio | CAIR intent tokens.
  torch::Tensor context_mask;         // Optional bool [B, L] for the video/DINO context (true = visible).
  torch::Tensor context_action_mask;  // Optional bool [B, L'] for the action context.
};

// Guided real-time chunking for a batch (model/rtc.h): per query, a target chunk and a soft mask that
// pull the one-step estimate of the clean chunk towards the frozen prefix at every flow step.
struct RtcGuidance {
  torch::Tensor target;        // [B, H, A] normalised prefix actions, model device/dtype (0 where weights are 0).
  torch::Tensor weights;       // [B, H, 1] soft masks, model device/dtype; a zero row samples that query plainly.
  std::vector<double> sigmas;  // Noise level fed at each step (the schedule's sigmas 0..N-1).
  double beta = 5.0;           // Clip of the guidance weight (RtcGuidanceWeight).
};

// Training-time RTC for a batch (ModelConfig::rtc.training_max_delay): the frozen steps enter every flow
// step clean, at flow time 0, with the target's values, as the model saw them in training. No backward pass.
struct RtcConditioning {
  torch::Tensor target;  // [B, H, A] normalised prefix actions, model device/dtype (only frozen steps are read).
  torch::Tensor frozen;  // bool [B, H] on the model device: true for the prefix steps; a false row samples plainly.
};

// Per-step tensors, recorded only when asked for (parity tests, debugging).
struct DenoiseTrace {
  std::vector<torch::Tensor> latents_in, velocity, latents_out;
};

class ActionDenoiser {
 public:
  // `mot` is shared, not copied; it must outlive the denoiser. Not thread-safe.
  ActionDenoiser(MixtureOfTransformers mot, int64_t horizon);

  // The conditioning after the experts' embeddings and, with `static_cache`, the prefilled prefix.
  struct Prepared {
    ExpertState video, dino;     // Clean current-frame tokens (t = 0).
    ExpertState action_context;  // Action context K/V per layer and RoPE; tokens filled per step.
    StaticPrefixCache cache;     // Empty when the cache is off.
    torch::Tensor joint_mask;    // Tri-branch mask over [video | dino | action] for the uncached path.
    bool cached = false;
  };

  // Runs the token embeddings, the context projections and (if `static_cache`) the prefix prefill.
  Prepared Prepare(const ActionConditioning& conditioning, bool static_cache);

  // Predicted velocity (noise - x0) for noisy actions `latents` [B, H, A] at timesteps `t` [B].
  torch::Tensor Velocity(const Prepared& prepared, const torch::Tensor& latents, const torch::Tensor& t);

  // Integrates from `noise` [B, H, A] over `timesteps`/`deltas` ([N] tensors on the model device,
  // model dtype): x <- x + v(x, t_i) * delta_i. No host synchronisation inside the loop. With
  // `conditioning` (may be null) its frozen steps are held at the target throughout (training-time RTC).
  torch::Tensor Denoise(const Prepared& prepared, const torch::Tensor& noise, const torch::Tensor& timesteps,
                        const torch::Tensor& deltas, DenoiseTrace* trace = nullptr,
                        const RtcConditioning* conditioning = nullptr);

  // Denoise with guided RTC (Black et al. 2025, Algorithm 1): each step's velocity is corrected by the
  // vector-Jacobian product, through the action expert only (the prefix K/V are constants), of the
  // weighted error between the target and the one-step clean estimate x - sigma v. Queries whose weight
  // row is zero get exactly the plain sampler's result. Needs autograd (it enables grad mode itself).
  // `conditioning` (may be null) serves the rows that use training-time RTC; their guidance rows must be zero.
  torch::Tensor DenoiseGuided(const Prepared& prepared, const torch::Tensor& noise, const torch::Tensor& timesteps,
                              const torch::Tensor& deltas, const RtcGuidance& guidance,
                              const RtcConditioning* conditioning = nullptr);

 private:
  // The action expert's per-layer modulation for each of the `timesteps` ([N]) at batch `batch`,
  // from one batched timestep embedding: [step][layer]. With `conditioning` the frozen steps get flow
  // time 0 (per-token modulation).
  std::vector<std::vector<LayerModulation>> StepModulations(const torch::Tensor& timesteps, int64_t batch,
                                                            const RtcConditioning* conditioning = nullptr);
  torch::Tensor VelocityWith(const Prepared& prepared, const torch::Tensor& latents,
                             std::vector<LayerModulation> layer_mods);

  MixtureOfTransformers mot_;
  int64_t horizon_;
};

}  // namespace stwam
