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

  VaeEncoder vae;
  DinoEncoder dino;
  torch::nn::Linear proprio_encoder{nullptr};
  MixtureOfTransformers mot;
  CairAdapter cair{nullptr};                    // Null when config.cair.enabled is false.
  Qwen3VlModel vlm{nullptr};                    // Frozen Qwen3-VL for CAIR; null when config.cair.enabled is false.
  std::unique_ptr<BpeTokenizer> vlm_tokenizer;  // Its tokenizer; null exactly when `vlm` is.
  std::unique_ptr<TextPipeline> text;           // Null when the model directory has no text encoder.
  std::string spm_model;                        // Serialized sentencepiece model of `text`.
  std::unique_ptr<ActionStateNormalizer> normalizer;

 private:
  explicit StwamModel(const ModelConfig& config);
  void LoadWeights(const std::string& dir);
  void InitRandom(uint64_t seed);

  ModelConfig config_;
};

}  // namespace stwam
