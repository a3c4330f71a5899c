#include "model/training/joint_flow_loss.h"

#include <array>
#include <sstream>
#include <stdexcept>

#include "model/mot/attention_mask.h"

namespace stwam {

namespace {

std::string Shape(const torch::Tensor& t) {
  std::ostringstream out;
  out << t.sizes();
  return out.str();
}

void Require(bool ok, const std::string& what) {
  if (!ok) throw std::invalid_argument("TrainingBatch: " + what);
}

torch::Tensor Randn(const torch::Tensor& like, const std::optional<at::Generator>& generator) {
  if (!generator) return torch::randn_like(like);
  // Drawn on the CPU generator in float32, then moved: reproducible across devices.
  return torch::randn(like.sizes(), *generator, torch::kFloat32).to(like.options());
}

// Replaces frame 0 of a noisy clip [B, C, F, ...] with the clean frame: the current observation is a
// condition, not a target.
torch::Tensor WithCleanFirstFrame(const torch::Tensor& noisy, const torch::Tensor& clean) {
  return torch::cat({clean.slice(2, 0, 1), noisy.slice(2, 1)}, 2);
}

// Mean over valid entries of `per_step` [B, N] (float32); `is_pad` optional bool [B, N].
torch::Tensor MaskedMean(const torch::Tensor& per_step, const torch::Tensor& is_pad) {
  if (!is_pad.defined()) return per_step.mean(1);
  auto valid = is_pad.logical_not().to(per_step.scalar_type());
  return (per_step * valid).sum(1) / valid.sum(1).clamp_min(1.0);
}

// Per-sample, per-frame MSE over (C, H, W) of [B, C, F, H, W] in float32 -> [B, F].
torch::Tensor FrameMse(const torch::Tensor& pred, const torch::Tensor& target) {
  return (pred.to(torch::kFloat32) - target.to(torch::kFloat32)).pow(2).mean({1, 3, 4});
}

// The three experts' velocity predictions for the noisy streams {vae, dino, action}, in one joint pass
// under the tri-branch training mask, into out->pred_*. `action_timesteps` is [B] or per token [B, H].
void PredictVelocities(MixtureOfTransformers& mot, const TrainingBatch& b, const std::array<torch::Tensor, 3>& noisy,
                       const torch::Tensor& t_video, const torch::Tensor& action_timesteps, JointLoss* out) {
  const auto device = b.vae_latents.device();
  ExpertState video, dino, action;
  TokenGrid vae_grid, dino_grid;
  auto& video_expert = mot->video();
  video.tokens = video_expert.EmbedLatents(noisy[0], &vae_grid);
  video.rope = video_expert.Rope(vae_grid).To(device);
  // Per-token timesteps: frame 0 is clean (t = 0), the futures carry the sample's t.
  video_expert.EmbedTimesteps(FrameTimesteps(t_video, vae_grid.frames, vae_grid.TokensPerFrame()), &video);
  video_expert.EmbedContext(b.context_video_dino, b.context_mask, &video);

  auto& dino_expert = mot->dino();
  dino.tokens = dino_expert.EmbedLatents(noisy[1], &dino_grid);
  dino.rope = dino_expert.Rope(dino_grid).To(device);
  dino_expert.EmbedTimesteps(FrameTimesteps(t_video, dino_grid.frames, dino_grid.TokensPerFrame()), &dino);
  dino_expert.EmbedContext(b.context_video_dino, b.context_mask, &dino);

  auto& action_expert = mot->action();
  action.tokens = action_expert.EmbedActions(noisy[2]);
  action.rope = action_expert.Rope(b.actions.size(1)).To(device);
  action_expert.EmbedTimesteps(action_timesteps, &action);
  action_expert.EmbedContext(b.context_action, b.context_action_mask, &action);

  MaskLayout layout;
  layout.vae_frames = vae_grid.frames;
  layout.vae_tokens_per_frame = vae_grid.TokensPerFrame();
  layout.dino_frames = dino_grid.frames;
  layout.dino_tokens_per_frame = dino_grid.TokensPerFrame();
  layout.action_tokens = b.actions.size(1);
  auto tokens = mot->ForwardJoint(video, dino, action, TriBranchAttentionMask(layout, device));
  out->pred_vae = video_expert.Head(tokens[0], video.t_emb, vae_grid);
  out->pred_dino = dino_expert.Head(tokens[1], dino.t_emb, dino_grid);
  out->pred_action = action_expert.Head(tokens[2]);
}

// Training-time RTC's per-sample delays: the given ones, else U{0..max_delay} (zeros for max_delay 0).
torch::Tensor ActionDelays(const torch::Tensor& given, int64_t batch, int64_t horizon, int64_t max_delay,
                           const std::optional<at::Generator>& generator) {
  if (given.defined()) {
    auto d = given.to(torch::kCPU, torch::kLong).reshape({-1});
    Require(d.size(0) == batch, "action_delay must be [B]");
    Require(batch == 0 || (d.min().item<int64_t>() >= 0 && d.max().item<int64_t>() < horizon),
            "action_delay must be in [0, H - 1]");
    return d;
  }
  if (max_delay == 0) return torch::zeros({batch}, torch::kLong);
  return generator ? torch::randint(0, max_delay + 1, {batch}, *generator, torch::kLong)
                   : torch::randint(0, max_delay + 1, {batch}, torch::kLong);
}

}  // namespace

JointFlowLoss::JointFlowLoss(MixtureOfTransformers mot, FlowMatchScheduler scheduler, JointLossWeights weights,
                             int64_t temporal_factor, int64_t rtc_max_delay)
    : mot_(std::move(mot)),
      scheduler_(scheduler),
      weights_(weights),
      temporal_factor_(temporal_factor),
      rtc_max_delay_(rtc_max_delay) {
  if (temporal_factor_ < 1) throw std::invalid_argument("JointFlowLoss: temporal_factor must be >= 1");
  if (rtc_max_delay_ < 0) throw std::invalid_argument("JointFlowLoss: rtc_max_delay must be >= 0");
}

void JointFlowLoss::CheckBatch(const TrainingBatch& b) const {
  Require(b.vae_latents.defined() && b.vae_latents.dim() == 5,
          "vae_latents must be [B, C, F, h, w], got " + (b.vae_latents.defined() ? Shape(b.vae_latents) : "undefined"));
  Require(b.dino_latents.defined() && b.dino_latents.dim() == 5, "dino_latents must be [B, D, T, h, w]");
  Require(b.actions.defined() && b.actions.dim() == 3, "actions must be [B, H, A]");
  const int64_t batch = b.vae_latents.size(0);
  const int64_t vae_frames = b.vae_latents.size(2), dino_frames = b.dino_latents.size(2);
  Require(b.dino_latents.size(0) == batch && b.actions.size(0) == batch, "batch sizes differ between latents/actions");
  Require(vae_frames >= 2, "a training clip needs at least one future VAE latent frame (F >= 2)");
  Require(dino_frames == 1 + temporal_factor_ * (vae_frames - 1),
          "dino_latents has " + std::to_string(dino_frames) + " frames; " + std::to_string(vae_frames) +
              " VAE latent frames need 1 + " + std::to_string(temporal_factor_) +
              " * (F - 1) = " + std::to_string(1 + temporal_factor_ * (vae_frames - 1)));
  Require(!b.image_is_pad.defined() || (b.image_is_pad.dim() == 2 && b.image_is_pad.size(1) == dino_frames),
          "image_is_pad must be [B, " + std::to_string(dino_frames) + "]");
  Require(!b.action_is_pad.defined() || (b.action_is_pad.dim() == 2 && b.action_is_pad.size(1) == b.actions.size(1)),
          "action_is_pad must be [B, H]");
  Require(b.context_video_dino.defined() && b.context_action.defined(), "contexts are required");
}

JointLoss JointFlowLoss::Compute(const TrainingBatch& b, const FlowDraws& draws,
                                 std::optional<at::Generator> generator) {
  CheckBatch(b);
  const int64_t batch = b.vae_latents.size(0), vae_frames = b.vae_latents.size(2);
  const auto data_options = b.vae_latents.options();
  JointLoss out;
  auto t_video = draws.timestep_video.defined() ? draws.timestep_video.to(data_options)
                                                : scheduler_.SampleTrainingT(batch, data_options, generator);
  auto t_action = draws.timestep_action.defined() ? draws.timestep_action.to(b.actions.options())
                                                  : scheduler_.SampleTrainingT(batch, b.actions.options(), generator);
  auto noise_vae = draws.noise_vae.defined() ? draws.noise_vae : Randn(b.vae_latents, generator);
  auto noise_dino = draws.noise_dino.defined() ? draws.noise_dino : Randn(b.dino_latents, generator);
  auto noise_action = draws.noise_action.defined() ? draws.noise_action : Randn(b.actions, generator);

  const auto sigma_video = scheduler_.SigmaFromTimestep(t_video);
  const auto sigma_action = scheduler_.SigmaFromTimestep(t_action);
  auto noisy_vae =
      WithCleanFirstFrame(FlowMatchScheduler::AddNoise(b.vae_latents, noise_vae, sigma_video), b.vae_latents);
  auto noisy_dino =
      WithCleanFirstFrame(FlowMatchScheduler::AddNoise(b.dino_latents, noise_dino, sigma_video), b.dino_latents);
  auto noisy_action = FlowMatchScheduler::AddNoise(b.actions, noise_action, sigma_action);
  // Training-time RTC: the prefix (steps < d) is given clean at flow time 0, as at inference.
  const int64_t horizon = b.actions.size(1);
  out.action_delay = ActionDelays(draws.action_delay, batch, horizon, rtc_max_delay_, generator);
  const bool any_prefix = out.action_delay.numel() > 0 && out.action_delay.max().item<int64_t>() > 0;
  torch::Tensor prefix;  // bool [B, H]
  if (any_prefix) {
    prefix = (torch::arange(horizon, torch::kLong).unsqueeze(0) < out.action_delay.unsqueeze(1)).to(b.actions.device());
    noisy_action = torch::where(prefix.unsqueeze(2), b.actions, noisy_action);
  }
  auto target_vae = FlowMatchScheduler::VelocityTarget(b.vae_latents, noise_vae);
  auto target_dino = FlowMatchScheduler::VelocityTarget(b.dino_latents, noise_dino);
  auto target_action = FlowMatchScheduler::VelocityTarget(b.actions, noise_action);

  const auto device = b.vae_latents.device();
  const auto action_timesteps =
      any_prefix ? torch::where(prefix, torch::zeros_like(t_action).unsqueeze(1), t_action.unsqueeze(1)) : t_action;
  PredictVelocities(mot_, b, {noisy_vae, noisy_dino, noisy_action}, t_video, action_timesteps, &out);

  // Video: future latent frames only; a latent frame is padding only if all the clip frames it
  // covers are.
  torch::Tensor vae_pad, dino_pad;
  if (b.image_is_pad.defined()) {
    auto tail = b.image_is_pad.to(device, torch::kBool).slice(1, 1);
    vae_pad = tail.reshape({batch, vae_frames - 1, temporal_factor_}).all(2);
    dino_pad = tail;
  }
  auto video_per_sample = MaskedMean(FrameMse(out.pred_vae.slice(2, 1), target_vae.slice(2, 1)), vae_pad);
  auto dino_per_sample = MaskedMean(FrameMse(out.pred_dino.slice(2, 1), target_dino.slice(2, 1)), dino_pad);
  auto action_per_step =
      (out.pred_action.to(torch::kFloat32) - target_action.to(torch::kFloat32)).pow(2).mean(2);  // [B, H]
  auto action_pad = b.action_is_pad.defined() ? b.action_is_pad.to(device, torch::kBool) : torch::Tensor();
  if (any_prefix) action_pad = action_pad.defined() ? action_pad.logical_or(prefix) : prefix;
  auto action_per_sample = MaskedMean(action_per_step, action_pad);

  out.weight_video = scheduler_.TrainingWeight(t_video).reshape({batch}).to(torch::kFloat32);
  out.weight_action = scheduler_.TrainingWeight(t_action).reshape({batch}).to(torch::kFloat32);
  out.video = (video_per_sample * out.weight_video).mean();
  out.dino = (dino_per_sample * out.weight_video).mean();
  out.action = (action_per_sample * out.weight_action).mean();
  out.total = weights_.video * out.video + weights_.dino * out.dino + weights_.action * out.action;
  return out;
}

}  // namespace stwam
