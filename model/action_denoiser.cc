#include "model/action_denoiser.h"

#include "model/mot/attention_mask.h"
#include "model/rtc.h"

namespace stwam {

ActionDenoiser::ActionDenoiser(MixtureOfTransformers mot, int64_t horizon) : mot_(std::move(mot)), horizon_(horizon) {}

ActionDenoiser::Prepared ActionDenoiser::Prepare(const ActionConditioning& c, bool static_cache) {
  Prepared p;
  const auto batch = c.vae_latents.size(0);
  auto zeros = torch::zeros({batch}, c.vae_latents.options());
  const auto device = c.vae_latents.device();

  TokenGrid vae_grid, dino_grid;
  auto& video = mot_->video();
  p.video.tokens = video.EmbedLatents(c.vae_latents, &vae_grid);
  p.video.rope = video.Rope(vae_grid).To(device);
  // Current frame only: every token is frame 0, so t = 0 for all of them; one embedding per
  // sample broadcasts exactly like the official per-token zeros.
  video.EmbedTimesteps(zeros, &p.video);
  video.EmbedContext(c.context_video_dino, c.context_mask, &p.video);

  auto& dino = mot_->dino();
  p.dino.tokens = dino.EmbedLatents(c.dino_latents, &dino_grid);
  p.dino.rope = dino.Rope(dino_grid).To(device);
  dino.EmbedTimesteps(zeros, &p.dino);
  dino.EmbedContext(c.context_video_dino, c.context_mask, &p.dino);

  auto& action = mot_->action();
  p.action_context.rope = action.Rope(horizon_).To(device);
  action.EmbedContext(c.context_action, c.context_action_mask, &p.action_context);

  // At inference the current VAE and DINO tokens see each other but not the actions, and the
  // actions see everything. So the prefix needs no mask among itself and the action rows need none
  // either; only the uncached joint pass needs the mask (to keep the prefix blind to actions).
  if (static_cache) {
    p.cache = mot_->PrefillStatic(p.video, p.dino, /*mask=*/{});
    p.cached = true;
  } else {
    MaskLayout layout;
    layout.vae_tokens_per_frame = vae_grid.Tokens();
    layout.dino_tokens_per_frame = dino_grid.Tokens();
    layout.action_tokens = horizon_;
    p.joint_mask = TriBranchAttentionMask(layout, device);
  }
  return p;
}

namespace {

// `x` with the conditioning's frozen steps replaced by its target (`x` itself without conditioning).
torch::Tensor Freeze(const torch::Tensor& x, const RtcConditioning* c) {
  return c ? torch::where(c->frozen.unsqueeze(2), c->target, x) : x;
}

}  // namespace

std::vector<std::vector<LayerModulation>> ActionDenoiser::StepModulations(const torch::Tensor& timesteps, int64_t batch,
                                                                          const RtcConditioning* conditioning) {
  auto& action = mot_->action();
  const int64_t steps = timesteps.size(0);
  // One embedding for every step's timestep and, with conditioning, one more row block for the clean
  // (t = 0) prefix tokens.
  auto t = timesteps.view({steps, 1}).expand({steps, batch}).reshape({-1});  // [steps * B]
  if (conditioning) t = torch::cat({t, torch::zeros({batch}, t.options())});
  ExpertState all;
  action.EmbedTimesteps(t, &all);
  const auto frozen = conditioning ? conditioning->frozen.unsqueeze(2) : torch::Tensor();  // [B, H, 1]
  auto clean = [&](const torch::Tensor& x) { return x.narrow(0, steps * batch, batch); };
  std::vector<std::vector<LayerModulation>> out(static_cast<size_t>(steps));
  for (size_t layer = 0; layer < static_cast<size_t>(mot_->config().num_layers); ++layer) {
    const LayerModulation m = action.block(layer).SplitModulation(all.t_mod);  // Each [rows, 1, D].
    for (int64_t i = 0; i < steps; ++i) {
      // Per token only with conditioning: [B, H, D], the frozen tokens modulated at t = 0.
      auto rows = [&](const torch::Tensor& x) {
        auto r = x.narrow(0, i * batch, batch);
        return conditioning ? torch::where(frozen, clean(x), r) : r;
      };
      out[static_cast<size_t>(i)].push_back({rows(m.shift_msa), rows(m.gain_msa), rows(m.gate_msa), rows(m.shift_mlp),
                                             rows(m.gain_mlp), rows(m.gate_mlp)});
    }
  }
  return out;
}

torch::Tensor ActionDenoiser::VelocityWith(const Prepared& p, const torch::Tensor& latents,
                                           std::vector<LayerModulation> layer_mods) {
  auto& action = mot_->action();
  ExpertState state;
  state.tokens = action.EmbedActions(latents);
  state.rope = p.action_context.rope;
  state.context = p.action_context.context;
  state.layer_mods = std::move(layer_mods);
  torch::Tensor out;
  if (p.cached) {
    out = mot_->ForwardActionCached(p.cache, state, /*mask=*/{});
  } else {
    out = mot_->ForwardJoint(p.video, p.dino, state, p.joint_mask)[2];
  }
  return action.Head(out);
}

torch::Tensor ActionDenoiser::Velocity(const Prepared& p, const torch::Tensor& latents, const torch::Tensor& t) {
  ExpertState timestep;
  mot_->action().EmbedTimesteps(t, &timestep);
  std::vector<LayerModulation> mods;
  for (size_t layer = 0; layer < static_cast<size_t>(mot_->config().num_layers); ++layer) {
    mods.push_back(mot_->action().block(layer).SplitModulation(timestep.t_mod));
  }
  return VelocityWith(p, latents, std::move(mods));
}

torch::Tensor ActionDenoiser::Denoise(const Prepared& p, const torch::Tensor& noise, const torch::Tensor& timesteps,
                                      const torch::Tensor& deltas, DenoiseTrace* trace,
                                      const RtcConditioning* conditioning) {
  auto x = Freeze(noise, conditioning);
  auto step_mods = StepModulations(timesteps, noise.size(0), conditioning);
  for (int64_t i = 0; i < timesteps.size(0); ++i) {
    auto v = VelocityWith(p, x, std::move(step_mods[static_cast<size_t>(i)]));
    auto next = Freeze(x + v * deltas[i], conditioning);
    if (trace) {
      trace->latents_in.push_back(x);
      trace->velocity.push_back(v);
      trace->latents_out.push_back(next);
    }
    x = next;
  }
  return x;
}

torch::Tensor ActionDenoiser::DenoiseGuided(const Prepared& p, const torch::Tensor& noise,
                                            const torch::Tensor& timesteps, const torch::Tensor& deltas,
                                            const RtcGuidance& g, const RtcConditioning* conditioning) {
  auto x = Freeze(noise, conditioning);
  auto step_mods = StepModulations(timesteps, noise.size(0), conditioning);
  for (int64_t i = 0; i < timesteps.size(0); ++i) {
    const double sigma = g.sigmas.at(static_cast<size_t>(i));
    torch::Tensor v, correction;
    {
      torch::AutoGradMode grad(true);
      auto xi = x.detach().requires_grad_(true);
      v = VelocityWith(p, xi, std::move(step_mods[static_cast<size_t>(i)]));
      auto x0 = xi - v * sigma;
      auto error = (g.target - x0.detach()) * g.weights;
      correction = torch::autograd::grad({(x0 * error).sum()}, {xi})[0];
    }
    // In this convention the flow runs towards sigma = 0 with negative deltas, so the correction that
    // moves the estimate towards the target enters the velocity with a minus sign.
    v = v.detach() - correction * RtcGuidanceWeight(sigma, g.beta);
    x = Freeze(x + v * deltas[i], conditioning);
  }
  return x;
}

}  // namespace stwam
