// Model directory I/O and module ownership for ST-WAM (shared by inference and training).
#include "model/stwam_model.h"

#include <filesystem>
#include <fstream>
#include <stdexcept>

#include "absl/strings/match.h"
#include "common/file_util.h"
#include "model/encoders/character_vocabulary.h"
#include "model/encoders/qwen3_vl/hf_config.h"
#include "model/io/checkpoint.h"
#include "model/io/safetensors.h"

namespace stwam {

namespace {

namespace fs = std::filesystem;

std::string Resolve(const std::string& dir, const std::string& file) {
  if (file.empty() || fs::path(file).is_absolute()) return file;
  return (fs::path(dir) / file).string();
}

void WriteFile(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  if (!out) throw std::runtime_error("cannot write " + path);
}

// The official checkpoint (torch.save zip, `.pt`/`.pth`/`.ckpt`) or its safetensors flattening.
TensorMap ReadCheckpointTensors(const std::string& path) {
  if (absl::EndsWith(path, ".safetensors")) return ReadSafetensors(path).tensors;
  return FlattenStateDicts(ReadTorchCheckpoint(path));
}

// Deterministic random initialisation for models that have not been trained: matrices get
// N(0, 1/fan_in), norm scales 1, biases 0, and the remaining free parameters (tokens, modulation
// tables, layer scales) small noise. Enough for well-conditioned activations at any size.
void InitRandomModule(torch::nn::Module& module) {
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

// A module's parameters and buffers in float32 on the CPU, the form every saved file uses whatever
// the training device and dtype were.
TensorMap CpuFloatState(const torch::nn::Module& module) {
  TensorMap out;
  for (const auto& [k, t] : StateDict(module)) out[k] = t.detach().to(torch::kCPU, torch::kFloat32);
  return out;
}

// Frozen encoders are never trained here: their parameters do not ask for gradients.
void Freeze(torch::nn::Module& module) {
  for (auto& p : module.parameters(/*recurse=*/true)) p.set_requires_grad(false);
}

}  // namespace

StwamModel::StwamModel(const ModelConfig& config)
    : config_(config),
      vae_(config.vae),
      dino_(config.dino),
      proprio_encoder_(config.state_dim, config.mot.text_dim),
      mot_(config.mot) {
  config_.Validate();
  if (config_.cair.enabled) {
    cair_ = CairAdapter(config_.cair, config_.dino.embed_dim, config_.mot.text_dim, config_.HistoryFrames());
    vlm_ = Qwen3VlModel(config_.vlm);
    Freeze(*vlm_);
  }
  Freeze(*vae_);
  Freeze(*dino_);
}

std::unique_ptr<StwamModel> StwamModel::Random(const ModelConfig& config, uint64_t seed) {
  std::unique_ptr<StwamModel> model(new StwamModel(config));
  model->InitRandom(seed);
  return model;
}

std::unique_ptr<StwamModel> StwamModel::Load(const std::string& model_dir) {
  const std::string config_path = (fs::path(model_dir) / "config.json").string();
  if (!fs::exists(config_path)) throw std::runtime_error(model_dir + " is not a model directory: no config.json");
  ModelConfig config = LoadConfigFile(config_path);
  if (config.cair.enabled && !config.vlm.hf_dir.empty()) {
    config.vlm = ReadHfQwen3VlConfig(Resolve(model_dir, config.vlm.hf_dir), config.vlm);
  }
  std::unique_ptr<StwamModel> model(new StwamModel(config));
  model->LoadWeights(model_dir);
  return model;
}

void StwamModel::InitRandom(uint64_t seed) {
  torch::manual_seed(seed);
  for (auto* m : AllModules()) InitRandomModule(*m);
  if (vlm_)
    vlm_tokenizer_ =
        std::make_unique<BpeTokenizer>(BpeTokenizer::FromJson(ByteLevelTestTokenizerJson(), "test tokenizer"));
  spm_model_ = CharacterLevelSentencePieceModel(config_.text.vocab_size);
  auto tokenizer = SentencePieceTokenizer::FromSerialized(spm_model_, "character vocabulary");
  TextEncoder encoder(config_.text);
  InitRandomModule(*encoder);
  text_ = std::make_unique<TextPipeline>(config_.text, std::move(tokenizer), StateDict(*encoder), "random init");
  normalizer_ = std::make_unique<ActionStateNormalizer>(
      ActionStateNormalizer::Identity(config_.action_dim, config_.state_dim, config_.normalization));
}

void StwamModel::LoadWeights(const std::string& dir) {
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
  if (cair_) {
    LoadCairWeights(*cair_, SubMap(tensors, "semantic_history_encoder."), checkpoint + " (semantic_history_encoder.*)");
  }

  const std::string dino_path = Resolve(dir, config_.dino.weights);
  LoadDinoWeights(*dino_, ReadSafetensors(dino_path).tensors, dino_path);
  const std::string vae_path = Resolve(dir, config_.vae.weights);
  LoadVaeWeights(*vae_, ReadSafetensors(vae_path).tensors, vae_path);
  Freeze(*vae_);
  Freeze(*dino_);
  if (vlm_ && !fs::exists(Resolve(dir, config_.vlm.weights))) {
    // CAIR without the vision-language model's files (e.g. the official checkpoint alone): the
    // adapter then reads PolicyQuery::vlm_hidden, and Policy::Act says so when a query lacks it.
    vlm_ = Qwen3VlModel(nullptr);
  }
  if (vlm_) {
    LoadQwen3VlWeights(*vlm_, Resolve(dir, config_.vlm.weights));
    Freeze(*vlm_);
    vlm_tokenizer_ = std::make_unique<BpeTokenizer>(BpeTokenizer::FromFile(Resolve(dir, config_.vlm.tokenizer)));
  }
  if (!config_.text.weights.empty()) {
    const std::string spm_path = Resolve(dir, config_.text.tokenizer);
    if (!ReadFile(spm_path, &spm_model_)) throw std::runtime_error("cannot open " + spm_path);
    auto tokenizer = SentencePieceTokenizer::FromSerialized(spm_model_, spm_path);
    const std::string text_path = Resolve(dir, config_.text.weights);
    text_ = std::make_unique<TextPipeline>(config_.text, std::move(tokenizer), ReadSafetensors(text_path).tensors,
                                           text_path);
  }
  normalizer_ = std::make_unique<ActionStateNormalizer>(ActionStateNormalizer::FromJsonFile(
      Resolve(dir, config_.dataset_stats), config_.normalization, config_.action_dim, config_.state_dim));
}

void StwamModel::Save(const std::string& dir) const {
  fs::create_directories(dir);
  SaveConfigFile(config_, (fs::path(dir) / "config.json").string());
  WriteFile(Resolve(dir, config_.dataset_stats), normalizer_->ToJson());
  TensorMap flat;
  // Saved in float32 on the CPU whatever the training device/dtype, like the official checkpoints.
  auto add = [&flat](const std::string& prefix, const torch::nn::Module& m) {
    for (auto& [k, t] : CpuFloatState(m)) flat[prefix + k] = std::move(t);
  };
  add("mot.", *mot_);
  add("proprio_encoder.", *proprio_encoder_);
  if (cair_) add("semantic_history_encoder.", *cair_);
  const std::string checkpoint = Resolve(dir, config_.checkpoint);
  if (absl::EndsWith(checkpoint, ".safetensors")) {
    WriteSafetensors(checkpoint, flat);
  } else {
    nlohmann::ordered_json extra = {{"step", nullptr}, {"torch_dtype", "torch.float32"}};
    WriteTorchCheckpoint(checkpoint, flat, extra);
  }
  WriteSafetensors(Resolve(dir, config_.dino.weights), CpuFloatState(*dino_));
  WriteSafetensors(Resolve(dir, config_.vae.weights), CpuFloatState(*vae_));
  if (vlm_ && config_.vlm.hf_dir.empty()) {  // A Hugging Face folder stays where it is.
    SaveQwen3VlWeights(*vlm_, Resolve(dir, config_.vlm.weights));
    const std::string tokenizer_path = Resolve(dir, config_.vlm.tokenizer);
    if (!fs::path(tokenizer_path).parent_path().empty()) fs::create_directories(fs::path(tokenizer_path).parent_path());
    WriteFile(tokenizer_path, vlm_tokenizer_->json());
  }
  if (text_) {
    WriteSafetensors(Resolve(dir, config_.text.weights), CpuFloatState(*text_->encoder()));
    WriteFile(Resolve(dir, config_.text.tokenizer), spm_model_);
  }
}

void StwamModel::To(const torch::Device& device, torch::ScalarType dtype) {
  for (auto* m : AllModules()) m->to(device, dtype);
  if (text_) text_->To(device, dtype);
  if (normalizer_) *normalizer_ = normalizer_->To(device);
}

std::vector<torch::nn::Module*> StwamModel::TrainableModules() {
  std::vector<torch::nn::Module*> mods = {mot_.get(), proprio_encoder_.get()};
  if (cair_) mods.push_back(cair_.get());
  return mods;
}

std::vector<torch::nn::Module*> StwamModel::AllModules() {
  std::vector<torch::nn::Module*> mods = {vae_.get(), dino_.get(), proprio_encoder_.get(), mot_.get()};
  if (cair_) mods.push_back(cair_.get());
  if (vlm_) mods.push_back(vlm_.get());
  return mods;
}

torch::Tensor StwamModel::VideoDinoContext(const torch::Tensor& text_context, const torch::Tensor& normalized_state) {
  auto proprio = proprio_encoder_->forward(normalized_state.to(text_context.scalar_type())).unsqueeze(1);
  return torch::cat({text_context, proprio}, 1);
}

void StwamModel::SetNormalizer(ActionStateNormalizer n, const torch::Device& device) {
  normalizer_ = std::make_unique<ActionStateNormalizer>(n.To(device));
}

void StwamModel::SetRtcTrainingMaxDelay(int max_delay) {
  ModelConfig updated = config_;
  updated.rtc.training_max_delay = max_delay;
  updated.Validate();
  config_ = updated;
}

}  // namespace stwam
