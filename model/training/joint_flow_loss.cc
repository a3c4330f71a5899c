#include "model/training/joint_flow_loss.h"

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

}  // namespace

JointFlowLoss::JointFlowLoss(MixtureOfTransformers mot, FlowMatchScheduler scheduler, JointLossWeights weights,
                             int64_t temporal_factor)
    : mot_(std::move(mot)), scheduler_(scheduler), weights_(weights), temporal_factor_(temporal_factor) {
  if (temporal_factor_ < 1) throw std::invalid_argument("JointFlowLoss: temporal_factor must be >= 1");
}

JointLoss JointFlowLoss::Compute(const TrainingBatch& b, const FlowDraws& draws,
                                 std::optional<at::Generator> generator) {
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
  auto target_vae = FlowMatchScheduler::VelocityTarget(b.vae_latents, noise_vae);
  auto target_dino = FlowMatchScheduler::VelocityTarget(b.dino_latents, noise_dino);
  auto target_action = FlowMatchScheduler::VelocityTarget(b.actions, noise_action);

  const auto device = b.vae_latents.device();
  ExpertState video, dino, action;
  TokenGrid vae_grid, dino_grid;
  auto& video_expert = mot_->video();
  video.tokens = video_expert.EmbedLatents(noisy_vae, &vae_grid);
  video.rope = video_expert.Rope(vae_grid).To(device);
  // Per-token timesteps: frame 0 is clean (t = 0), the futures carry the sample's t.
  video_expert.EmbedTimesteps(FrameTimesteps(t_video, vae_grid.frames, vae_grid.TokensPerFrame()), &video);
  video_expert.EmbedContext(b.context_video_dino, b.context_mask, &video);

  auto& dino_expert = mot_->dino();
  dino.tokens = dino_expert.EmbedLatents(noisy_dino, &dino_grid);
  dino.rope = dino_expert.Rope(dino_grid).To(device);
  dino_expert.EmbedTimesteps(FrameTimesteps(t_video, dino_grid.frames, dino_grid.TokensPerFrame()), &dino);
  dino_expert.EmbedContext(b.context_video_dino, b.context_mask, &dino);

  auto& action_expert = mot_->action();
  action.tokens = action_expert.EmbedActions(noisy_action);
  action.rope = action_expert.Rope(b.actions.size(1)).To(device);
  action_expert.EmbedTimesteps(t_action, &action);
  action_expert.EmbedContext(b.context_action, b.context_action_mask, &action);

  MaskLayout layout;
  layout.vae_frames = vae_grid.frames;
  layout.vae_tokens_per_frame = vae_grid.TokensPerFrame();
  layout.dino_frames = dino_grid.frames;
  layout.dino_tokens_per_frame = dino_grid.TokensPerFrame();
  layout.action_tokens = b.actions.size(1);
  auto mask = TriBranchAttentionMask(layout, device);

  auto tokens = mot_->ForwardJoint(video, dino, action, mask);
  out.pred_vae = video_expert.Head(tokens[0], video.t_emb, vae_grid);
  out.pred_dino = dino_expert.Head(tokens[1], dino.t_emb, dino_grid);
  out.pred_action = action_expert.Head(tokens[2]);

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
