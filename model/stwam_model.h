// The modules of one ST-WAM model and the files of its model directory. `Policy` runs such a
// model for inference; the trainer optimises its trainable part (MoT, proprio encoder, CAIR) and
// saves it in the official checkpoint layout.
#pragma once

#include <torch/torch.h>

#include <memory>
#include <string>
#include <vector>

#include "model/cair.h"
#include "model/config.h"
#include "model/encoders/bpe_tokenizer.h"
#include "model/encoders/dino_encoder.h"
#include "model/encoders/qwen3_vl/qwen3_vl_encoder.h"
#include "model/encoders/text_pipeline.h"
#include "model/encoders/vae_encoder.h"
#include "model/mot/mixture_of_transformers.h"
#include "model/normalizer.h"

namespace stwam {

// Owns its modules. Not thread-safe: callers serialise access (Policy does; the trainer is one
// thread). The frozen encoders (vae, dino, text) never receive gradients.
class StwamModel {
 public:
  // Reads config.json, the dataset stats, the checkpoint (torch.save `.pt` or `.safetensors`), the
  // DINO/VAE weights, when configured the text encoder, and with CAIR the Qwen3-VL weights
  // (vlm.weights: .safetensors or HF shard index) and tokenizer.json from `model_dir`, on the CPU in fp32.
  // Without the vlm.weights file the model has no VLM and CAIR reads PolicyQuery::vlm_hidden instead.
  // Throws std::runtime_error (WeightError for weight files) naming the path and the problem.
  static std::unique_ptr<StwamModel> Load(const std::string& model_dir);

  // Deterministic random weights from `seed` (every module, the frozen encoders included), identity
  // normalisation, a character-level tokenizer and (with CAIR) the byte-level test tokenizer for the VLM. Throws
  // std::invalid_argument for an invalid config.
  static std::unique_ptr<StwamModel> Random(const ModelConfig& config, uint64_t seed);

  // Writes a directory that Load reads back: config.json, dataset stats, the checkpoint with the
  // official payload keys (mot.*, proprio_encoder.*, semantic_history_encoder.*) and the frozen
  // encoders' files (the VLM with Hugging Face key names). Throws std::runtime_error on I/O errors.
  void Save(const std::string& model_dir) const;

  // Moves every module, the text encoder and the normaliser to `device`/`dtype`.
  void To(const torch::Device& device, torch::ScalarType dtype);

  // The modules that training updates, in a fixed order (mot, proprio_encoder, then CAIR if enabled).
  std::vector<torch::nn::Module*> TrainableModules();
  // Every module that Save writes and To moves.
  std::vector<torch::nn::Module*> AllModules();

  // [B, L, text_dim] text contexts + normalised states [B, state_dim] -> the video/DINO context
  // [B, L + 1, text_dim]: the text tokens followed by one proprio token (official build_inputs).
  torch::Tensor VideoDinoContext(const torch::Tensor& text_context, const torch::Tensor& normalized_state);

  // Replaces the normaliser (e.g. with statistics the trainer computed). Takes effect on `device`.
  void SetNormalizer(ActionStateNormalizer normalizer, const torch::Device& device = torch::kCPU);

  const ModelConfig& config() const { return config_; }
  // Records in config().rtc.training_max_delay how the weights were trained (training-time RTC up to
  // that delay; 0 = not). Throws std::invalid_argument outside [0, action_horizon / 2].
  void SetRtcTrainingMaxDelay(int max_delay);

  // The modules. Each accessor returns a LibTorch holder, a shared handle to the model's own module (not a
  // copy): calls through it see and change the model's weights. Thread safety as for the model.
  VaeEncoder vae() const { return vae_; }
  DinoEncoder dino() const { return dino_; }
  MixtureOfTransformers mot() const { return mot_; }
  // Null holders when config().cair.enabled is false; vlm() also when the model directory has no VLM weights.
  CairAdapter cair() const { return cair_; }
  Qwen3VlModel vlm() const { return vlm_; }
  // The VLM's tokenizer: null exactly when vlm() is. Owned by the model.
  const BpeTokenizer* vlm_tokenizer() const { return vlm_tokenizer_.get(); }
  // The text encoder with its tokenizer: null when the model directory has none. Owned by the model.
  const TextPipeline* text() const { return text_.get(); }
  // Never null once Load or Random returned. Owned by the model; SetNormalizer replaces it.
  const ActionStateNormalizer& normalizer() const { return *normalizer_; }

 private:
  explicit StwamModel(const ModelConfig& config);
  void LoadWeights(const std::string& dir);
  void InitRandom(uint64_t seed);

  ModelConfig config_;
  VaeEncoder vae_;
  DinoEncoder dino_;
  torch::nn::Linear proprio_encoder_{nullptr};
  MixtureOfTransformers mot_;
  CairAdapter cair_{nullptr};
  Qwen3VlModel vlm_{nullptr};
  std::unique_ptr<BpeTokenizer> vlm_tokenizer_;
  std::unique_ptr<TextPipeline> text_;
  std::string spm_model_;  // The serialized sentencepiece model of text_, written back by Save.
  std::unique_ptr<ActionStateNormalizer> normalizer_;
};

}  // namespace stwam
