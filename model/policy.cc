// The ST-WAM action path: frozen encoders -> contexts -> Mixture-of-Transformers flow sampling.
#include "model/policy.h"

#include <ATen/CPUGeneratorImpl.h>
#include <torch/cuda.h>

#include <algorithm>
#include <chrono>
#include <sstream>
#include <stdexcept>

#include "model/action_denoiser.h"
#include "model/flow_scheduler.h"
#include "model/stwam_model.h"
#include "model/vision_language.h"

namespace stwam {

namespace {

using Clock = std::chrono::steady_clock;

void SyncDevice(const torch::Device& device) {
  if (device.is_cuda()) torch::cuda::synchronize(device.index());
}

double Millis(Clock::time_point a, Clock::time_point b) {
  return std::chrono::duration<double, std::milli>(b - a).count();
}

std::string QueryError(size_t i, const std::string& what) { return "query " + std::to_string(i) + ": " + what; }

std::string Shape(const torch::Tensor& t) {
  std::ostringstream out;
  out << t.sizes();
  return out.str();
}

class StwamPolicy final : public Policy {
 public:
  StwamPolicy(std::unique_ptr<StwamModel> model, const PolicyOptions& options)
      : model_(std::move(model)),
        config_(model_->config()),
        options_(options),
        scheduler_(config_.num_train_timesteps, config_.sigma_shift) {
    model_->To(options_.device, options_.dtype);
    for (auto* m : model_->AllModules()) m->eval();
    if (model_->vlm()) vlm_ = std::make_unique<Qwen3VlEncoder>(model_->vlm(), *model_->vlm_tokenizer());
    denoiser_ = std::make_unique<ActionDenoiser>(model_->mot(), config_.action_horizon);
    schedule_ = scheduler_.Inference(config_.num_inference_steps,
                                     torch::TensorOptions().device(options_.device).dtype(options_.dtype));
  }

  void Save(const std::string& dir) const override { model_->Save(dir); }

  const ModelConfig& config() const override { return config_; }
  const PolicyOptions& options() const override { return options_; }

  std::shared_ptr<const TextContext> EncodeInstruction(const std::string& instruction) override {
    if (!model_->text()) throw std::runtime_error("this model has no text encoder (config.text.weights is empty)");
    auto ctx = std::make_shared<TextContext>();
    ctx->instruction = instruction;
    ctx->context = model_->text()->Encode(instruction).to(options_.device, options_.dtype);
    return ctx;
  }

  torch::Tensor EncodeHistoryFrames(const torch::Tensor& images) override {
    torch::NoGradGuard no_grad;
    CheckImages(images, "images");
    return model_->dino()->EncodeFrames(images.to(options_.device, options_.dtype)).to(torch::kCPU, torch::kFloat32);
  }

  PolicyOutput Act(const std::vector<PolicyQuery>& batch) override {
    if (batch.empty()) throw std::invalid_argument("Act needs at least one query");
    for (size_t i = 0; i < batch.size(); ++i) Validate(batch[i], i);
    // Guided RTC differentiates through the action expert. Everything else runs in inference mode,
    // which drops autograd's bookkeeping (about a tenth of a CPU chunk); its results are copied out
    // of it so that callers may change them in place.
    if (std::any_of(batch.begin(), batch.end(), [&](const PolicyQuery& q) { return q.rtc && !Conditioned(*q.rtc); })) {
      torch::NoGradGuard no_grad;
      return Run(batch, /*guided=*/true);
    }
    PolicyOutput out;
    {
      c10::InferenceMode inference;
      out = Run(batch, /*guided=*/false);
    }
    out.actions = out.actions.clone();
    out.current_dino = out.current_dino.clone();
    return out;
  }

 private:
  PolicyOutput Run(const std::vector<PolicyQuery>& batch, bool guided) {
    const auto start = Clock::now();
    const auto device = options_.device;
    const auto model = torch::TensorOptions().device(device).dtype(options_.dtype);
    PolicyOutput out;

    std::vector<torch::Tensor> images, states, contexts, noises;
    for (const auto& q : batch) {
      images.push_back(q.image);
      states.push_back(q.state.to(torch::kFloat32));
      contexts.push_back(q.text->context.to(device, options_.dtype));
      noises.push_back(InitialNoise(q.noise_seed));
    }
    auto image = torch::stack(images).to(model);

    auto t0 = Clock::now();
    ActionConditioning c;
    c.vae_latents = model_->vae()->EncodeImages(image).unsqueeze(2);
    SyncDevice(device);
    auto t1 = Clock::now();
    auto dino = model_->dino()->EncodeFrames(image);  // [B, D, h, w]
    c.dino_latents = dino.unsqueeze(2);
    SyncDevice(device);
    auto t2 = Clock::now();
    out.timings.vae = Millis(t0, t1);
    out.timings.dino = Millis(t1, t2);

    auto state = model_->normalizer().NormalizeState(torch::stack(states).to(device)).to(options_.dtype);
    c.context_video_dino = model_->VideoDinoContext(torch::stack(contexts), state);
    c.context_action = c.context_video_dino;
    if (model_->cair()) {
      auto t3 = Clock::now();
      auto [vlm_hidden, vlm_mask] = VisionLanguageStates(batch, image);
      SyncDevice(device);
      auto t4 = Clock::now();
      auto intent = model_->cair()->Forward(vlm_hidden, vlm_mask, HistoryLatents(batch, dino));
      c.context_action = torch::cat({c.context_video_dino, intent.to(options_.dtype)}, 1);
      SyncDevice(device);
      out.timings.vlm = Millis(t3, t4);
      out.timings.cair = Millis(t4, Clock::now());
    }

    auto t5 = Clock::now();
    auto prepared = denoiser_->Prepare(c, options_.static_cache);
    SyncDevice(device);
    auto t6 = Clock::now();
    auto noise = torch::cat(noises).to(model);
    const auto conditioning = Conditioning(batch, model);
    const RtcConditioning* conditioned = conditioning.frozen.defined() ? &conditioning : nullptr;
    auto actions =
        guided ? denoiser_->DenoiseGuided(prepared, noise, schedule_.timesteps, schedule_.deltas,
                                          Guidance(batch, model), conditioned)
               : denoiser_->Denoise(prepared, noise, schedule_.timesteps, schedule_.deltas, nullptr, conditioned);
    out.actions = model_->normalizer().UnnormalizeAction(actions.to(torch::kFloat32)).to(torch::kCPU).contiguous();
    for (size_t i = 0; i < batch.size(); ++i) {
      if (const auto& rtc = batch[i].rtc) {
        out.actions[static_cast<int64_t>(i)].narrow(0, 0, rtc->delay).copy_(rtc->prefix.narrow(0, 0, rtc->delay));
      }
    }
    out.current_dino = dino.to(torch::kCPU, torch::kFloat32).contiguous();
    auto end = Clock::now();
    out.timings.prefill = Millis(t5, t6);
    out.timings.denoise = Millis(t6, end);
    out.timings.total = Millis(start, end);
    return out;
  }

  torch::Tensor InitialNoise(const std::optional<uint64_t>& seed) const {
    // Same draw as the official torch.randn((1, H, A), generator=Generator("cpu").manual_seed(seed)).
    const std::vector<int64_t> shape = {1, config_.action_horizon, config_.action_dim};
    auto noise = seed ? torch::randn(shape, at::detail::createCPUGenerator(*seed), torch::kFloat32)
                      : torch::randn(shape, torch::kFloat32);
    if (config_.action_noise_scale != 1.0) noise.mul_(config_.action_noise_scale);
    return noise;
  }

  void CheckImages(const torch::Tensor& images, const std::string& what) const {
    if (!images.defined() || images.dim() != 4 || images.size(1) != 3 || images.size(2) != config_.image_height ||
        images.size(3) != config_.image_width) {
      throw std::invalid_argument(what + " must be [N, 3, " + std::to_string(config_.image_height) + ", " +
                                  std::to_string(config_.image_width) + "], got " +
                                  (images.defined() ? Shape(images) : "undefined"));
    }
  }

  void Validate(const PolicyQuery& q, size_t i) const {
    if (!q.image.defined() || q.image.dim() != 3 || q.image.size(0) != 3 || q.image.size(1) != config_.image_height ||
        q.image.size(2) != config_.image_width) {
      throw std::invalid_argument(QueryError(i, "image must be [3, " + std::to_string(config_.image_height) + ", " +
                                                    std::to_string(config_.image_width) + "], got " +
                                                    (q.image.defined() ? Shape(q.image) : "undefined")));
    }
    if (!q.state.defined() || q.state.dim() != 1 || q.state.size(0) != config_.state_dim) {
      throw std::invalid_argument(QueryError(i, "state must have " + std::to_string(config_.state_dim) + " values"));
    }
    if (!torch::isfinite(q.state).all().item<bool>()) {
      throw std::invalid_argument(QueryError(i, "state has NaN or infinite values"));
    }
    if (!q.text || !q.text->context.defined()) throw std::invalid_argument(QueryError(i, "text context missing"));
    const auto& ctx = q.text->context;
    if (ctx.dim() != 2 || ctx.size(0) != config_.text.max_length || ctx.size(1) != config_.mot.text_dim) {
      throw std::invalid_argument(QueryError(i, "text context must be [" + std::to_string(config_.text.max_length) +
                                                    ", " + std::to_string(config_.mot.text_dim) + "], got " +
                                                    Shape(ctx)));
    }
    if (q.history_dino.defined()) {
      const auto& h = q.history_dino;
      if (h.dim() != 4 || h.size(0) != config_.dino.embed_dim || h.size(1) != config_.HistoryFrames() ||
          h.size(2) != config_.DinoGridHeight() || h.size(3) != config_.DinoGridWidth()) {
        throw std::invalid_argument(QueryError(i, "history_dino must be [" + std::to_string(config_.dino.embed_dim) +
                                                      ", " + std::to_string(config_.HistoryFrames()) + ", " +
                                                      std::to_string(config_.DinoGridHeight()) + ", " +
                                                      std::to_string(config_.DinoGridWidth()) + "], got " + Shape(h)));
      }
    }
    if (q.vlm_hidden.defined() &&
        (q.vlm_hidden.dim() != 2 || q.vlm_hidden.size(1) != config_.cair.vlm_dim || !q.vlm_mask.defined() ||
         q.vlm_mask.dim() != 1 || q.vlm_mask.size(0) != q.vlm_hidden.size(0))) {
      throw std::invalid_argument(
          QueryError(i, "vlm_hidden must be [L, " + std::to_string(config_.cair.vlm_dim) + "] with a [L] vlm_mask"));
    }
    if (q.rtc) {
      const auto error = RtcRequestError(*q.rtc, config_.action_horizon, config_.action_dim);
      if (!error.empty()) throw std::invalid_argument(QueryError(i, error));
    }
  }

  // Whether a request is served by training-time RTC (conditioning) rather than guidance: the model
  // was trained for it, up to this delay.
  bool Conditioned(const RtcRequest& rtc) const {
    return config_.rtc.training_max_delay > 0 && rtc.delay <= config_.rtc.training_max_delay;
  }

  // The query's prefix, normalised, in a zero [H, A] float32 CPU tensor.
  torch::Tensor NormalizedPrefix(const RtcRequest& rtc) const {
    auto out = torch::zeros({config_.action_horizon, config_.action_dim}, torch::kFloat32);
    auto normalized = model_->normalizer().NormalizeAction(rtc.prefix.to(options_.device, torch::kFloat32));
    out.narrow(0, 0, rtc.prefix.size(0)).copy_(normalized.to(torch::kCPU));
    return out;
  }

  // The training-time-RTC rows of a batch; undefined tensors when no query is Conditioned.
  RtcConditioning Conditioning(const std::vector<PolicyQuery>& batch, const torch::TensorOptions& model) const {
    const int64_t b = static_cast<int64_t>(batch.size()), h = config_.action_horizon;
    RtcConditioning c;
    if (std::none_of(batch.begin(), batch.end(), [&](const PolicyQuery& q) { return q.rtc && Conditioned(*q.rtc); })) {
      return c;
    }
    auto target = torch::zeros({b, h, config_.action_dim}, torch::kFloat32);
    auto frozen = torch::zeros({b, h}, torch::kBool);
    for (int64_t i = 0; i < b; ++i) {
      const auto& rtc = batch[static_cast<size_t>(i)].rtc;
      if (!rtc || !Conditioned(*rtc)) continue;
      target[i].copy_(NormalizedPrefix(*rtc));
      frozen[i].narrow(0, 0, rtc->delay).fill_(true);
    }
    c.target = target.to(model);
    c.frozen = frozen.to(options_.device);
    return c;
  }

  // The guided-RTC targets and soft masks of a batch, in the model's normalised action space; a query
  // without rtc, or Conditioned, gets a zero mask row.
  RtcGuidance Guidance(const std::vector<PolicyQuery>& batch, const torch::TensorOptions& model) const {
    const int64_t b = static_cast<int64_t>(batch.size()), h = config_.action_horizon;
    RtcGuidance g;
    auto target = torch::zeros({b, h, config_.action_dim}, torch::kFloat32);
    auto weights = torch::zeros({b, h, 1}, torch::kFloat32);
    for (int64_t i = 0; i < b; ++i) {
      const auto& rtc = batch[static_cast<size_t>(i)].rtc;
      if (!rtc || Conditioned(*rtc)) continue;
      target[i].copy_(NormalizedPrefix(*rtc));
      weights[i].select(1, 0).copy_(RtcPrefixWeights(h, rtc->delay, rtc->execution_horizon, rtc->prefix.size(0)));
    }
    g.target = target.to(model);
    g.weights = weights.to(model);
    const auto sigmas = schedule_.sigmas.accessor<float, 1>();
    for (int64_t i = 0; i + 1 < schedule_.sigmas.size(0); ++i) g.sigmas.push_back(sigmas[i]);
    g.beta = config_.rtc.beta;
    return g;
  }

  // [B, D, T, h, w] history latents; a query without history uses its current frame in every slot
  // (what the clamping rule gives at the first step of an episode).
  torch::Tensor HistoryLatents(const std::vector<PolicyQuery>& batch, const torch::Tensor& current_dino) const {
    std::vector<torch::Tensor> rows;
    for (size_t i = 0; i < batch.size(); ++i) {
      if (batch[i].history_dino.defined()) {
        rows.push_back(batch[i].history_dino.to(current_dino.device(), current_dino.scalar_type()));
      } else {
        rows.push_back(current_dino[i].unsqueeze(1).expand({-1, config_.HistoryFrames(), -1, -1}));
      }
    }
    return torch::stack(rows);
  }

  // Vision-language hidden states and mask for CAIR: given per query (right-padded to the longest),
  // or computed by the vision-language encoder.
  std::pair<torch::Tensor, torch::Tensor> VisionLanguageStates(const std::vector<PolicyQuery>& batch,
                                                               const torch::Tensor& images) {
    size_t given = 0;
    int64_t max_len = 0;
    for (const auto& q : batch) {
      if (q.vlm_hidden.defined()) {
        ++given;
        max_len = std::max(max_len, q.vlm_hidden.size(0));
      }
    }
    if (given == batch.size()) {
      const int64_t b = static_cast<int64_t>(batch.size());
      auto hidden = torch::zeros({b, max_len, config_.cair.vlm_dim}, images.options());
      auto mask = torch::zeros({b, max_len}, torch::TensorOptions().dtype(torch::kBool).device(images.device()));
      for (int64_t i = 0; i < b; ++i) {
        const auto& q = batch[static_cast<size_t>(i)];
        const int64_t len = q.vlm_hidden.size(0);
        hidden[i].slice(0, 0, len).copy_(q.vlm_hidden);
        mask[i].slice(0, 0, len).copy_(q.vlm_mask.to(torch::kBool));
      }
      return {hidden, mask};
    }
    if (given != 0) throw std::invalid_argument("either every query of a batch carries vlm_hidden or none does");
    if (!vlm_) {
      throw std::runtime_error(
          "CAIR is enabled but this model has no vision-language encoder; pass vlm_hidden or disable cair");
    }
    std::vector<std::string> prompts;
    for (const auto& q : batch) prompts.push_back(q.text->instruction);
    auto out = vlm_->Encode(images, prompts);
    return {out.hidden, out.mask};
  }

  std::unique_ptr<StwamModel> model_;
  const ModelConfig& config_;
  PolicyOptions options_;
  std::unique_ptr<VisionLanguageEncoder> vlm_;
  FlowMatchScheduler scheduler_;
  InferenceSchedule schedule_;
  std::unique_ptr<ActionDenoiser> denoiser_;
};

}  // namespace

torch::ScalarType ParseDtype(const std::string& name) {
  if (name == "float32" || name == "fp32") return torch::kFloat32;
  if (name == "bfloat16" || name == "bf16") return torch::kBFloat16;
  if (name == "float16" || name == "fp16") return torch::kFloat16;
  throw std::invalid_argument("dtype must be float32, bfloat16 or float16 (or fp32, bf16, fp16), not '" + name + "'");
}

std::unique_ptr<Policy> Policy::Random(const ModelConfig& config, uint64_t seed, const PolicyOptions& options) {
  return std::make_unique<StwamPolicy>(StwamModel::Random(config, seed), options);
}

std::unique_ptr<Policy> Policy::Load(const std::string& model_dir, const PolicyOptions& options) {
  return std::make_unique<StwamPolicy>(StwamModel::Load(model_dir), options);
}

std::unique_ptr<Policy> Policy::FromModel(std::unique_ptr<StwamModel> model, const PolicyOptions& options) {
  if (!model) throw std::invalid_argument("Policy::FromModel needs a model");
  return std::make_unique<StwamPolicy>(std::move(model), options);
}

}  // namespace stwam
