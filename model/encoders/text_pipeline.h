// Instruction string -> ST-WAM text context: prompt template, Wan's "whitespace" cleaning,
// sentencepiece tokenisation (T5 style: eos, pad to max_length) and the umT5 encoder with
// ST-WAM's zeroing of the padded positions.
#pragma once

#include <torch/torch.h>

#include <string>
#include <vector>

#include "model/config.h"
#include "model/encoders/sentencepiece_tokenizer.h"
#include "model/encoders/text_encoder.h"
#include "model/io/tensor_map.h"

namespace stwam {

// Wan's `clean="whitespace"`: HTML entities unescaped twice, every run of Unicode whitespace
// replaced by one space, leading/trailing whitespace removed. Not done: ftfy.fix_text (upstream
// skips it too when ftfy is not installed) and HTML named entities beyond amp, lt, gt, quot,
// apos and nbsp.
std::string CleanPromptWhitespace(const std::string& text);

class TextPipeline {
 public:
  // Builds the encoder from `config`, strictly loads `weights` (WeightError on mismatch, `what`
  // names the source) and moves it to `device`/`dtype`.
  TextPipeline(const TextEncoderConfig& config, SentencePieceTokenizer tokenizer, const TensorMap& weights,
               const std::string& what, torch::Device device = torch::kCPU, torch::ScalarType dtype = torch::kFloat);

  // Reads the tokenizer model and a safetensors weight file (errors as FromFile/ReadSafetensors).
  static TextPipeline Load(const TextEncoderConfig& config, const std::string& tokenizer_path,
                           const std::string& weights_path, torch::Device device = torch::kCPU,
                           torch::ScalarType dtype = torch::kFloat);

  // config.prompt_template with every "{task}" replaced by `instruction`, then cleaned.
  std::string Prompt(const std::string& instruction) const;

  // Token ids and mask of Prompt(instruction), padded/truncated to config.max_length.
  SentencePieceTokenizer::T5Encoding Tokenize(const std::string& instruction) const;

  // The context ST-WAM feeds its experts: [max_length, dim] in the pipeline's dtype/device, zero
  // past the real length (eos included). Thread-safe; runs without autograd.
  torch::Tensor Encode(const std::string& instruction) const;

  // Batched form: [B, max_length, dim], identical per row to Encode.
  torch::Tensor EncodeBatch(const std::vector<std::string>& instructions) const;

  // Moves the encoder to `device`/`dtype`. Not thread-safe with respect to Encode.
  void To(const torch::Device& device, torch::ScalarType dtype);

  const SentencePieceTokenizer& tokenizer() const { return tokenizer_; }
  const TextEncoder& encoder() const { return encoder_; }

 private:
  TextEncoderConfig config_;
  SentencePieceTokenizer tokenizer_;
  TextEncoder encoder_{nullptr};
  torch::Device device_;
};

}  // namespace stwam
