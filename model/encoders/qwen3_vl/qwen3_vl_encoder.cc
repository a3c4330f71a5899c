#include "model/encoders/qwen3_vl/qwen3_vl_encoder.h"

#include <algorithm>
#include <filesystem>
#include <fstream>
#include <map>
#include <nlohmann/json.hpp>
#include <sstream>
#include <stdexcept>

#include "model/encoders/qwen3_vl/image_processor.h"
#include "model/io/safetensors.h"

namespace stwam {

namespace {

namespace fs = std::filesystem;

bool EndsWith(const std::string& s, const std::string& suffix) {
  return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}

// The user turn opens with the image; the prompt follows it, then the assistant turn is opened
// (Qwen3-VL's chat template for [{"type": "image"}, {"type": "text"}] with add_generation_prompt).
constexpr const char* kPrefix = "<|im_start|>user\n<|vision_start|>";
constexpr const char* kSuffixOpen = "<|vision_end|>";
constexpr const char* kSuffixClose = "<|im_end|>\n<|im_start|>assistant\n";

}  // namespace

Qwen3VlModelImpl::Qwen3VlModelImpl(const VlmConfig& config) : config_(config) {
  visual = register_module("visual", Qwen3VlVisionTower(config));
  language_model = register_module("language_model", Qwen3VlTextDecoder(config));
}

int64_t Qwen3VlParameterCount(const VlmConfig& c) {
  auto linear = [](int64_t in, int64_t out, bool bias) { return in * out + (bias ? out : 0); };
  const int64_t h = c.hidden_dim, hd = c.head_dim, v = c.vision_dim;
  const int64_t text_layer =
      linear(h, int64_t{c.num_heads} * hd, false) + 2 * linear(h, int64_t{c.num_kv_heads} * hd, false) +
      linear(int64_t{c.num_heads} * hd, h, false) + 2 * hd + 3 * linear(h, c.ffn_dim, false) + 2 * h;
  const int64_t text = int64_t{c.vocab_size} * h + text_layer * c.num_layers + h;
  const int64_t vision_block = 4 * v + linear(v, 3 * v, true) + linear(v, v, true) + linear(v, c.vision_ffn_dim, true) +
                               linear(c.vision_ffn_dim, v, true);
  const int64_t grouped = v * c.spatial_merge_size * c.spatial_merge_size;
  const int64_t merger_mlp = linear(grouped, grouped, true) + linear(grouped, h, true);
  const int64_t patch = 3 * int64_t{c.temporal_patch_size} * c.patch_size * c.patch_size;
  const int64_t vision = linear(patch, v, true) + int64_t{c.num_position_embeddings} * v +
                         vision_block * c.vision_layers + (2 * v + merger_mlp) +
                         static_cast<int64_t>(c.deepstack_layers.size()) * (2 * grouped + merger_mlp);
  return text + vision;
}

void LoadQwen3VlWeights(Qwen3VlModelImpl& model, const std::string& path) {
  std::vector<std::string> files;
  if (EndsWith(path, ".json")) {
    std::ifstream in(path);
    if (!in) throw WeightError("cannot open Qwen3-VL shard index " + path);
    nlohmann::json index;
    try {
      index = nlohmann::json::parse(in);
    } catch (const std::exception& e) {
      throw WeightError(path + ": not valid JSON: " + e.what());
    }
    if (!index.contains("weight_map") || !index["weight_map"].is_object()) {
      throw WeightError(path + ": a shard index needs an object 'weight_map'");
    }
    std::map<std::string, bool> seen;
    for (auto it = index["weight_map"].begin(); it != index["weight_map"].end(); ++it) {
      const std::string shard = (fs::path(path).parent_path() / it.value().get<std::string>()).string();
      if (!seen[shard]) files.push_back(shard);
      seen[shard] = true;
    }
  } else {
    files.push_back(path);
  }
  TensorMap tensors;
  for (const auto& f : files) {
    for (auto& [k, t] : ReadSafetensors(f).tensors) {
      if (k.rfind("lm_head.", 0) == 0) continue;
      if (k.rfind("model.", 0) != 0)
        throw WeightError(f + ": unexpected key " + k + " (expected model.* or lm_head.*)");
      tensors[k.substr(6)] = t;
    }
  }
  LoadStrict(model, tensors, path, {}, "model.");
}

void SaveQwen3VlWeights(const Qwen3VlModelImpl& model, const std::string& path) {
  TensorMap flat;
  for (const auto& [k, t] : StateDict(model)) flat["model." + k] = t.detach().to(torch::kCPU, torch::kFloat32);
  if (!fs::path(path).parent_path().empty()) fs::create_directories(fs::path(path).parent_path());
  if (!EndsWith(path, ".json")) {
    WriteSafetensors(path, flat);
    return;
  }
  const std::string shard = "model-00001-of-00001.safetensors";
  WriteSafetensors((fs::path(path).parent_path() / shard).string(), flat);
  nlohmann::ordered_json index = {{"metadata", nlohmann::ordered_json::object()},
                                  {"weight_map", nlohmann::ordered_json::object()}};
  for (const auto& [k, t] : flat) index["weight_map"][k] = shard;
  std::ofstream out(path, std::ios::trunc);
  out << index.dump(2) << "\n";
  if (!out) throw std::runtime_error("cannot write " + path);
}

Qwen3VlEncoder::Qwen3VlEncoder(Qwen3VlModel model, BpeTokenizer tokenizer)
    : model_(std::move(model)), tokenizer_(std::move(tokenizer)) {
  for (const char* t : {"<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>"}) {
    if (tokenizer_.TokenId(t) < 0) throw std::invalid_argument(std::string("Qwen3-VL tokenizer lacks the token ") + t);
  }
  if (tokenizer_.vocab_size() > model_->config().vocab_size) {
    throw std::invalid_argument("Qwen3-VL tokenizer has " + std::to_string(tokenizer_.vocab_size()) +
                                " ids but vlm.vocab_size is " + std::to_string(model_->config().vocab_size));
  }
  image_pad_ = tokenizer_.TokenId("<|image_pad|>");
  pad_ = std::max<int64_t>(tokenizer_.TokenId("<|endoftext|>"), 0);
  prefix_ = tokenizer_.Encode(kPrefix);
}

Qwen3VlInputs Qwen3VlEncoder::BuildInputs(const std::vector<std::string>& prompts, int64_t grid_h,
                                          int64_t grid_w) const {
  const int64_t m = model_->config().spatial_merge_size;
  const int64_t gh = grid_h / m, gw = grid_w / m, n_image = gh * gw;
  const int64_t b = static_cast<int64_t>(prompts.size());
  const int64_t p = static_cast<int64_t>(prefix_.size());
  std::vector<std::vector<int64_t>> suffixes;
  int64_t max_len = 0;
  for (const auto& prompt : prompts) {
    suffixes.push_back(tokenizer_.Encode(std::string(kSuffixOpen) + prompt + kSuffixClose));
    max_len = std::max(max_len, p + n_image + static_cast<int64_t>(suffixes.back().size()));
  }
  Qwen3VlInputs in;
  in.image_offset = p;
  in.image_tokens = n_image;
  in.input_ids = torch::full({b, max_len}, pad_, torch::kInt64);
  in.mask = torch::zeros({b, max_len}, torch::kBool);
  in.position_ids = torch::ones({3, b, max_len}, torch::kInt64);
  auto ids = in.input_ids.accessor<int64_t, 2>();
  auto mask = in.mask.accessor<bool, 2>();
  auto pos = in.position_ids.accessor<int64_t, 3>();
  for (int64_t i = 0; i < b; ++i) {
    int64_t t = 0;
    auto put = [&](int64_t id, int64_t pt, int64_t ph, int64_t pw) {
      ids[i][t] = id;
      mask[i][t] = true;
      pos[0][i][t] = pt;
      pos[1][i][t] = ph;
      pos[2][i][t] = pw;
      ++t;
    };
    for (int64_t k = 0; k < p; ++k) put(prefix_[static_cast<size_t>(k)], k, k, k);
    // Image tokens: t fixed, (h, w) over the merged grid, all offset by the text before them.
    for (int64_t r = 0; r < gh; ++r)
      for (int64_t c = 0; c < gw; ++c) put(image_pad_, p, p + r, p + c);
    const int64_t next = p + std::max(gh, gw);  // One past the largest image position.
    const auto& suffix = suffixes[static_cast<size_t>(i)];
    for (size_t k = 0; k < suffix.size(); ++k) {
      const int64_t q = next + static_cast<int64_t>(k);
      put(suffix[k], q, q, q);
    }
  }
  auto causal = torch::ones({max_len, max_len}, torch::kBool).tril();
  auto eye = torch::eye(max_len, torch::kBool);
  in.attention = (causal.unsqueeze(0) & in.mask.unsqueeze(1)) | eye.unsqueeze(0);
  in.attention = in.attention.unsqueeze(1);
  return in;
}

VisionLanguageOutput Qwen3VlEncoder::Encode(const torch::Tensor& images, const std::vector<std::string>& prompts) {
  if (!images.defined() || images.dim() != 4 || images.size(1) != 3) {
    throw std::invalid_argument("Qwen3-VL Encode: images must be [B, 3, H, W]");
  }
  if (static_cast<int64_t>(prompts.size()) != images.size(0)) {
    throw std::invalid_argument("Qwen3-VL Encode: " + std::to_string(prompts.size()) + " prompts for " +
                                std::to_string(images.size(0)) + " images");
  }
  torch::NoGradGuard no_grad;
  const auto& w = model_->language_model->embed_tokens->weight;
  auto pixels = PreprocessQwen3VlImages(images.to(w.device()), model_->config());
  auto inputs = BuildInputs(prompts, pixels.grid_h, pixels.grid_w);
  auto vision = model_->visual->forward(pixels.pixel_values, pixels.grid_t, pixels.grid_h, pixels.grid_w);
  if (vision.embeds.size(1) != inputs.image_tokens) {
    throw std::runtime_error("Qwen3-VL: the vision tower produced " + std::to_string(vision.embeds.size(1)) +
                             " tokens for " + std::to_string(inputs.image_tokens) + " image placeholders");
  }
  auto embeds = model_->language_model->embed_tokens(inputs.input_ids.to(w.device()));
  embeds.slice(1, inputs.image_offset, inputs.image_offset + inputs.image_tokens).copy_(vision.embeds);
  VisionLanguageOutput out;
  out.hidden = model_->language_model->forward(embeds, inputs.position_ids, inputs.attention, vision.deepstack,
                                               inputs.image_offset);
  out.mask = inputs.mask.to(w.device());
  return out;
}

}  // namespace stwam
