// The ST-WAM action path: frozen encoders -> contexts -> Mixture-of-Transformers flow sampling.
#include "model/policy.h"

#include <ATen/CPUGeneratorImpl.h>
#include <torch/cuda.h>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <stdexcept>

#include "model/action_denoiser.h"
#include "model/cair.h"
#include "model/encoders/character_vocabulary.h"
#include "model/encoders/dino_encoder.h"
#include "model/encoders/text_pipeline.h"
#include "model/encoders/vae_encoder.h"
#include "model/flow_scheduler.h"
#include "model/io/checkpoint.h"
#include "model/io/safetensors.h"
#include "model/normalizer.h"
#include "model/vision_language.h"

namespace stwam {

namespace {

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

std::string Resolve(const std::string& dir, const std::string& file) {
  if (file.empty() || fs::path(file).is_absolute()) return file;
  return (fs::path(dir) / file).string();
}

bool EndsWith(const std::string& s, const std::string& suffix) {
  return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}

std::string ReadFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::runtime_error("cannot open " + path);
  std::stringstream buffer;
  buffer << in.rdbuf();
  return buffer.str();
}

void WriteFile(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  if (!out) throw std::runtime_error("cannot write " + path);
}

// The official checkpoint (torch.save zip, `.pt`/`.pth`/`.ckpt`) or its safetensors flattening.
TensorMap ReadCheckpointTensors(const std::string& path) {
  if (EndsWith(path, ".safetensors")) return ReadSafetensors(path).tensors;
  return FlattenStateDicts(ReadTorchCheckpoint(path));
}

// Deterministic random initialisation for models that have not been trained: matrices get
// N(0, 1/fan_in), norm scales 1, biases 0, and the remaining free parameters (tokens, modulation
// tables, layer scales) small noise. Enough for well-conditioned activations at any size.
void InitRandom(torch::nn::Module& module) {
  torch::NoGradGuard no_grad;
  for (auto& item : module.named_parameters(/*recurse=*/true)) {
    const std::string& name = item.key();
    auto& p = item.value();
    const std::string leaf = name.substr(name.rfind('.') + 1);
    if (leaf == "bias" || leaf == "in_proj_bias") {
      p.zero_();
    } else if ((leaf == "weight" || leaf == "in_proj_weight") && p.dim() >= 2) {
      const double fan_in = static_cast<double>(p.numel() / p.size(0));
      p.normal_(0.0, 1.0 / std::sqrt(fan_in));
    } else if (leaf == "weight") {
      p.fill_(1.0);
    } else {
      p.normal_(0.0, 0.1);
    }
  }
}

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
  StwamPolicy(const ModelConfig& config, const PolicyOptions& options)
      : config_(config),
        options_(options),
        vae_(config.vae),
        dino_(config.dino),
        proprio_encoder_(config.state_dim, config.mot.text_dim),
        mot_(config.mot),
        scheduler_(config.num_train_timesteps, config.sigma_shift) {
    config_.Validate();
    if (config_.cair.enabled) {
      cair_ = CairAdapter(config_.cair, config_.dino.embed_dim, config_.mot.text_dim, config_.HistoryFrames());
    }
  }

  // Random weights, identity normalisation and a character-level tokenizer.
  void InitRandomWeights(uint64_t seed) {
    torch::manual_seed(seed);
    for (auto* m : Modules()) InitRandom(*m);
    spm_model_ = CharacterLevelSentencePieceModel(config_.text.vocab_size);
    auto tokenizer = SentencePieceTokenizer::FromSerialized(spm_model_, "character vocabulary");
    TextEncoder encoder(config_.text);
    InitRandom(*encoder);
    text_ = std::make_unique<TextPipeline>(config_.text, std::move(tokenizer), StateDict(*encoder), "random init",
                                           options_.device, options_.dtype);
    normalizer_ = std::make_unique<ActionStateNormalizer>(
        ActionStateNormalizer::Identity(config_.action_dim, config_.state_dim, config_.normalization));
    Finish();
  }

  void LoadWeights(const std::string& dir) {
    const std::string checkpoint = Resolve(dir, config_.checkpoint);
    TensorMap tensors = ReadCheckpointTensors(checkpoint);
    std::vector<std::string> unknown;
    for (const auto& [name, t] : tensors) {
      const bool known = name.rfind("mot.", 0) == 0 || name.rfind("proprio_encoder.", 0) == 0 ||
                         (cair_ && name.rfind("semantic_history_encoder.", 0) == 0);
      if (!known) unknown.push_back(name);
    }
    if (!unknown.empty()) {
      std::string msg = checkpoint + ": unexpected keys (" + std::to_string(unknown.size()) + "):";
      for (size_t i = 0; i < unknown.size() && i < 20; ++i) msg += "\n    " + unknown[i];
      if (!config_.cair.enabled && tensors.count("semantic_history_encoder.out.weight")) {
        msg += "\n  (the checkpoint has a CAIR adapter but config.json sets cair.enabled = false)";
      }
      throw WeightError(msg);
    }
    LoadStrict(*mot_, SubMap(tensors, "mot."), checkpoint, {}, "mot.");
    LoadStrict(*proprio_encoder_, SubMap(tensors, "proprio_encoder."), checkpoint, {}, "proprio_encoder.");
    if (cair_)
      LoadCairWeights(*cair_, SubMap(tensors, "semantic_history_encoder."),
                      checkpoint + " (semantic_history_encoder.*)");

    const std::string dino_path = Resolve(dir, config_.dino.weights);
    LoadDinoWeights(*dino_, ReadSafetensors(dino_path).tensors, dino_path);
    const std::string vae_path = Resolve(dir, config_.vae.weights);
    LoadVaeWeights(*vae_, ReadSafetensors(vae_path).tensors, vae_path);
    if (!config_.text.weights.empty()) {
      const std::string spm_path = Resolve(dir, config_.text.tokenizer);
      spm_model_ = ReadFile(spm_path);
      auto tokenizer = SentencePieceTokenizer::FromSerialized(spm_model_, spm_path);
      const std::string text_path = Resolve(dir, config_.text.weights);
      text_ = std::make_unique<TextPipeline>(config_.text, std::move(tokenizer), ReadSafetensors(text_path).tensors,
                                             text_path, options_.device, options_.dtype);
    }
    normalizer_ = std::make_unique<ActionStateNormalizer>(ActionStateNormalizer::FromJsonFile(
        Resolve(dir, config_.dataset_stats), config_.normalization, config_.action_dim, config_.state_dim));
    Finish();
  }

  void Save(const std::string& dir) const override {
    fs::create_directories(dir);
    SaveConfigFile(config_, (fs::path(dir) / "config.json").string());
    WriteFile(Resolve(dir, config_.dataset_stats), normalizer_->ToJson());
    TensorMap flat;
    for (const auto& [k, t] : StateDict(*mot_)) flat["mot." + k] = t;
    for (const auto& [k, t] : StateDict(*proprio_encoder_)) flat["proprio_encoder." + k] = t;
    if (cair_) {
      for (const auto& [k, t] : StateDict(*cair_)) flat["semantic_history_encoder." + k] = t;
    }
    const std::string checkpoint = Resolve(dir, config_.checkpoint);
    if (EndsWith(checkpoint, ".safetensors")) {
      WriteSafetensors(checkpoint, flat);
    } else {
      nlohmann::ordered_json extra = {{"step", nullptr}, {"torch_dtype", "torch.float32"}};
      WriteTorchCheckpoint(checkpoint, flat, extra);
    }
    WriteSafetensors(Resolve(dir, config_.dino.weights), StateDict(*dino_));
    WriteSafetensors(Resolve(dir, config_.vae.weights), StateDict(*vae_));
    if (text_) {
      WriteSafetensors(Resolve(dir, config_.text.weights), StateDict(*text_->encoder()));
      WriteFile(Resolve(dir, config_.text.tokenizer), spm_model_);
    }
  }

  const ModelConfig& config() const override { return config_; }
  const PolicyOptions& options() const override { return options_; }

  std::shared_ptr<const TextContext> EncodeInstruction(const std::string& instruction) override {
    if (!text_) throw std::runtime_error("this model has no text encoder (config.text.weights is empty)");
    auto ctx = std::make_shared<TextContext>();
    ctx->instruction = instruction;
    ctx->context = text_->Encode(instruction).to(options_.device, options_.dtype);
    return ctx;
  }

  torch::Tensor EncodeHistoryFrames(const torch::Tensor& images) override {
    torch::NoGradGuard no_grad;
    CheckImages(images, "images");
    return dino_->EncodeFrames(images.to(options_.device, options_.dtype)).to(torch::kCPU, torch::kFloat32);
  }

  PolicyOutput Act(const std::vector<PolicyQuery>& batch) override {
    torch::NoGradGuard no_grad;
    if (batch.empty()) throw std::invalid_argument("Act needs at least one query");
    for (size_t i = 0; i < batch.size(); ++i) Validate(batch[i], i);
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
    c.vae_latents = vae_->EncodeImages(image).unsqueeze(2);
    SyncDevice(device);
    auto t1 = Clock::now();
    auto dino = dino_->EncodeFrames(image);  // [B, D, h, w]
    c.dino_latents = dino.unsqueeze(2);
    SyncDevice(device);
    auto t2 = Clock::now();
    out.timings.vae = Millis(t0, t1);
    out.timings.dino = Millis(t1, t2);

    auto state = normalizer_->NormalizeState(torch::stack(states).to(device)).to(options_.dtype);
    auto proprio = proprio_encoder_->forward(state).unsqueeze(1);  // Token after the text tokens.
    c.context_video_dino = torch::cat({torch::stack(contexts), proprio}, 1);
    c.context_action = c.context_video_dino;
    if (cair_) {
      auto t3 = Clock::now();
      auto [vlm_hidden, vlm_mask] = VisionLanguageStates(batch, image);
      SyncDevice(device);
      auto t4 = Clock::now();
      auto intent = cair_->Forward(vlm_hidden, vlm_mask, HistoryLatents(batch, dino));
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
    auto actions = denoiser_->Denoise(prepared, noise, schedule_.timesteps, schedule_.deltas);
    out.actions = normalizer_->UnnormalizeAction(actions.to(torch::kFloat32)).to(torch::kCPU).contiguous();
    out.current_dino = dino.to(torch::kCPU, torch::kFloat32).contiguous();
    auto end = Clock::now();
    out.timings.prefill = Millis(t5, t6);
    out.timings.denoise = Millis(t6, end);
    out.timings.total = Millis(start, end);
    return out;
  }

 private:
  std::vector<torch::nn::Module*> Modules() {
    std::vector<torch::nn::Module*> mods = {vae_.get(), dino_.get(), proprio_encoder_.get(), mot_.get()};
    if (cair_) mods.push_back(cair_.get());
    return mods;
  }

  // Moves everything to the target device/dtype and precomputes the sampling schedule.
  void Finish() {
    for (auto* m : Modules()) {
      m->to(options_.device, options_.dtype);
      m->eval();
    }
    *normalizer_ = normalizer_->To(options_.device);
    denoiser_ = std::make_unique<ActionDenoiser>(mot_, config_.action_horizon);
    schedule_ = scheduler_.Inference(config_.num_inference_steps,
                                     torch::TensorOptions().device(options_.device).dtype(options_.dtype));
    if (options_.num_threads > 0) torch::set_num_threads(options_.num_threads);
  }

  torch::Tensor InitialNoise(const std::optional<uint64_t>& seed) const {
    // Same draw as the official torch.randn((1, H, A), generator=Generator("cpu").manual_seed(seed)).
    const std::vector<int64_t> shape = {1, config_.action_horizon, config_.action_dim};
    if (seed) {
      auto gen = at::detail::createCPUGenerator(*seed);
      return torch::randn(shape, gen, torch::kFloat32);
    }
    return torch::randn(shape, torch::kFloat32);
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

  ModelConfig config_;
  PolicyOptions options_;
  VaeEncoder vae_;
  DinoEncoder dino_;
  torch::nn::Linear proprio_encoder_;
  MixtureOfTransformers mot_;
  CairAdapter cair_{nullptr};
  std::unique_ptr<VisionLanguageEncoder> vlm_;
  std::unique_ptr<TextPipeline> text_;
  std::string spm_model_;
  std::unique_ptr<ActionStateNormalizer> normalizer_;
  FlowMatchScheduler scheduler_;
  InferenceSchedule schedule_;
  std::unique_ptr<ActionDenoiser> denoiser_;
};

}  // namespace

std::unique_ptr<Policy> Policy::FromConfig(const ModelConfig& config, uint64_t seed, const PolicyOptions& options) {
  auto policy = std::make_unique<StwamPolicy>(config, options);
  policy->InitRandomWeights(seed);
  return policy;
}

std::unique_ptr<Policy> Policy::Load(const std::string& model_dir, const PolicyOptions& options) {
  const std::string config_path = (fs::path(model_dir) / "config.json").string();
  if (!fs::exists(config_path)) throw std::runtime_error(model_dir + " is not a model directory: no config.json");
  auto policy = std::make_unique<StwamPolicy>(LoadConfigFile(config_path), options);
  policy->LoadWeights(model_dir);
  return policy;
}

}  // namespace stwam
